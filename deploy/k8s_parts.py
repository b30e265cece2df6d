"""The pieces of the generated manifests (deploy/generate.py): labels, pod and container
security, the signing-key init copy, volumes, a one-replica Deployment's head, a Service."""

from __future__ import annotations

NAMESPACE = "edgempc"
CONFIGMAP = "edgempc-config"
SECRET = "edgempc-signing"
UID = 10001  # the images' non-root user (deploy/*.Dockerfile)


def _pod_security() -> str:
    return (
        "      securityContext:\n"
        "        runAsNonRoot: true\n"
        f"        runAsUser: {UID}\n"
        f"        runAsGroup: {UID}\n"
        f"        fsGroup: {UID}\n"
        "        seccompProfile:\n"
        "          type: RuntimeDefault\n"
    )


CONTAINER_SECURITY = (
    "          securityContext:\n"
    "            allowPrivilegeEscalation: false\n"
    "            readOnlyRootFilesystem: true\n"
    "            capabilities:\n"
    '              drop: ["ALL"]\n'
)


def _key_init(image: str) -> str:
    # Secret files are root-owned and, with fsGroup, kubelet adds group read (0400 -> 0440):
    # the process refuses a key that group/others can read, and a non-root user cannot read a
    # root-owned 0400 file. So an init container (same non-root user, reading through fsGroup)
    # copies the key into a memory-backed emptyDir as the process's own 0400 file.
    return (
        "      initContainers:\n"
        "        - name: signing-key\n"
        f"          image: {image}\n"
        "          imagePullPolicy: IfNotPresent\n"
        '          command: ["sh", "-c", "install -m 0400 /secret-src/key /secrets/key"]\n'
        + CONTAINER_SECURITY
        + "          volumeMounts:\n"
        "            - name: signing-secret\n"
        "              mountPath: /secret-src\n"
        "              readOnly: true\n"
        "            - name: signing-key\n"
        "              mountPath: /secrets\n"
    )


def volumes() -> str:
    return (
        "      volumes:\n"
        "        - name: config\n"
        "          configMap:\n"
        f"            name: {CONFIGMAP}\n"
        "        - name: signing-secret\n"
        "          secret:\n"
        f"            secretName: {SECRET}\n"
        "            defaultMode: 0400\n"
        "            items:\n"
        "              - key: key\n"
        "                path: key\n"
        "        - name: signing-key\n"
        "          emptyDir:\n"
        "            medium: Memory\n"
        "            sizeLimit: 1Mi\n"
        "        - name: data\n"
        "          emptyDir:\n"
        "            sizeLimit: 2Gi\n"
        "        - name: tmp\n"
        "          emptyDir:\n"
        "            sizeLimit: 256Mi\n"
    )


MOUNTS = (
    "          volumeMounts:\n"
    "            - name: config\n"
    "              mountPath: /config\n"
    "              readOnly: true\n"
    "            - name: signing-key\n"
    "              mountPath: /secrets\n"
    "              readOnly: true\n"
    "            - name: data\n"
    "              mountPath: /data\n"
    "            - name: tmp\n"
    "              mountPath: /tmp\n"
)


def _labels(component: str, i: int | None, role: str | None, indent: str) -> str:
    out = f"{indent}app.kubernetes.io/name: {component}\n"
    if i is not None:
        out += f'{indent}edgempc/vehicle: "{i}"\n'
    if role is not None:
        out += f"{indent}edgempc/role: {role}\n"
    return out


def _meta(name: str, component: str, i: int | None, role: str | None = None) -> str:
    return (
        f"metadata:\n  name: {name}\n  namespace: {NAMESPACE}\n  labels:\n"
        + _labels(component, i, role, "    ")
        + "    app.kubernetes.io/part-of: edgempc\n"
    )


def deployment_head(
    name: str, app: str, i: int | None, image: str, role: str | None = None, key: bool = True
) -> str:
    """A one-replica Recreate Deployment of one pod, up to its container list (never two
    pods of one name at once: a vehicle's edge is one process, its standby another)."""
    return (
        "apiVersion: apps/v1\nkind: Deployment\n"
        + _meta(name, app, i, role)
        + "spec:\n  replicas: 1\n  strategy:\n    type: Recreate\n"
        "  selector:\n    matchLabels:\n"
        + _labels(app, i, role, "      ")
        + "  template:\n    metadata:\n      labels:\n"
        + _labels(app, i, role, "        ")
        + "        app.kubernetes.io/part-of: edgempc\n"
        "    spec:\n"
        "      automountServiceAccountToken: false\n"
        + _pod_security()
        + (_anti_affinity(i) if role is not None else "")
        + (_key_init(image) if key else "")
        + "      containers:\n"
    )


def _anti_affinity(i: int | None) -> str:
    # A standby on the primary's node dies with it: prefer another node for each of the pair.
    return (
        "      affinity:\n"
        "        podAntiAffinity:\n"
        "          preferredDuringSchedulingIgnoredDuringExecution:\n"
        "            - weight: 100\n"
        "              podAffinityTerm:\n"
        "                topologyKey: kubernetes.io/hostname\n"
        "                labelSelector:\n"
        "                  matchLabels:\n"
        + _labels("edgempc-edge", i, None, "                    ")
    )


def service(name: str, component: str, i: int | None, port: str, proto: str, num: int) -> str:
    return (
        "apiVersion: v1\nkind: Service\n"
        + _meta(name, component, i)
        + "spec:\n  type: ClusterIP\n  selector:\n"
        + _labels(component, i, None, "    ")
        + "  ports:\n"
        f"    - name: {port}\n"
        f"      protocol: {proto}\n"
        f"      port: {num}\n"
        f"      targetPort: {port}\n"
    )

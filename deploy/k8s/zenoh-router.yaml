# The zenoh router the edges' buses join as clients (configmap.yaml: bus-cluster.toml) and that
# `edgempc watch` / `edgempc record` reach from elsewhere (kubectl port-forward svc/zenoh-router
# 7447). Multicast scouting off: endpoints are explicit, as in configs/bus.toml. The tag matches
# the eclipse-zenoh Python package the project pins (1.10.2); it was not pulled here.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: zenoh-router
  namespace: edgempc
  labels:
    app.kubernetes.io/name: zenoh-router
    app.kubernetes.io/part-of: edgempc
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: zenoh-router
  template:
    metadata:
      labels:
        app.kubernetes.io/name: zenoh-router
        app.kubernetes.io/part-of: edgempc
    spec:
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: zenohd
          image: eclipse/zenoh:1.10.2
          imagePullPolicy: IfNotPresent
          args:
            - "--listen"
            - "tcp/0.0.0.0:7447"
            - "--no-multicast-scouting"
          env:
            - name: RUST_LOG
              value: "info"
            - name: HOME
              value: "/tmp"
          ports:
            - name: zenoh
              containerPort: 7447
              protocol: TCP
          readinessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 20
          resources:
            requests:
              cpu: "100m"
              memory: "64Mi"
            limits:
              memory: "256Mi"
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
---
apiVersion: v1
kind: Service
metadata:
  name: zenoh-router
  namespace: edgempc
  labels:
    app.kubernetes.io/name: zenoh-router
    app.kubernetes.io/part-of: edgempc
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: zenoh-router
  ports:
    - name: zenoh
      protocol: TCP
      port: 7447
      targetPort: zenoh

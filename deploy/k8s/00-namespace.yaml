# Everything of edgempc lives in this namespace (files apply in name order: this one first).
apiVersion: v1
kind: Namespace
metadata:
  name: edgempc
  labels:
    app.kubernetes.io/part-of: edgempc
    pod-security.kubernetes.io/enforce: restricted

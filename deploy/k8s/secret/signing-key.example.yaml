# EXAMPLE ONLY: the shape of the MAVLink 2 signing key Secret the edges and vehicles mount.
# Its value is a placeholder that `load_key` refuses (not 32 bytes, not 64 hex characters), so
# applying this file by mistake makes every pod fail with a signing error, never fly with a
# known key. It sits in a subfolder so `kubectl apply -f deploy/k8s/` does not apply it (nor
# overwrite the real one). Create the real Secret from a key file instead:
#
#   python -c "from mavlink_bridge.signing import write_key; write_key('signing.key')"
#   kubectl -n edgempc create secret generic edgempc-signing --from-file=key=signing.key
#
# and give the same key file to anything else that talks to the vehicles.
apiVersion: v1
kind: Secret
metadata:
  name: edgempc-signing
  namespace: edgempc
  labels:
    app.kubernetes.io/part-of: edgempc
type: Opaque
stringData:
  key: "REPLACE-ME-with-kubectl-create-secret-see-comment"

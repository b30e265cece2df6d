"""Deployment files (Dockerfiles, Kubernetes manifests) and the generator of the manifests."""

# The Zenoh router every hgcr process of the cluster meets on (`zenoh:7447` inside the cluster).
# Workers on other hosts reach it through their own router linked to it (compose.worker.yaml):
# expose it with a LoadBalancer or NodePort Service of your own, or change `type` below.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: zenoh
  labels: {app.kubernetes.io/name: zenoh, app.kubernetes.io/part-of: hgcr}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: zenoh}
  template:
    metadata:
      labels: {app.kubernetes.io/name: zenoh, app.kubernetes.io/part-of: hgcr}
    spec:
      containers:
        - name: zenoh
          image: eclipse/zenoh:1.10.2
          args: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting", "--rest-http-port", "127.0.0.1:8000"]
          ports:
            - {name: zenoh, containerPort: 7447, protocol: TCP}
          readinessProbe:   # the admin space answers through the REST plugin once the router routes
            exec:
              command: ["wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
            periodSeconds: 2
            failureThreshold: 30
          resources:
            requests: {cpu: 250m, memory: 128Mi}
---
apiVersion: v1
kind: Service
metadata:
  name: zenoh
  labels: {app.kubernetes.io/name: zenoh, app.kubernetes.io/part-of: hgcr}
spec:
  type: ClusterIP
  selector: {app.kubernetes.io/name: zenoh}
  ports:
    - {name: zenoh, port: 7447, targetPort: zenoh, protocol: TCP}

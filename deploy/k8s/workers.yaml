# Actors and NMPC demonstration workers: stateless, scaled with `kubectl scale deployment/actor
# --replicas=N`. Each takes its worker id, and so its seed stream, from its pod's hostname.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
  labels: {app.kubernetes.io/name: actor, app.kubernetes.io/part-of: hgcr}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: actor}
  template:
    metadata:
      labels: {app.kubernetes.io/name: actor, app.kubernetes.io/part-of: hgcr}
    spec:
      containers:
        - name: actor
          image: hgcr:latest
          imagePullPolicy: IfNotPresent
          args: ["actor"]
          env:
            - {name: ZENOH_CONNECT, value: "tcp/zenoh:7447"}
            - {name: HGCR_RUN, value: k8s}
            - {name: HGCR_TASK, value: diagonal-fold}
            - {name: HGCR_MODE, value: simple}
            - {name: HGCR_POLICY, value: learned}
            - {name: HGCR_TEST_EVERY, value: "5"}
            - {name: RUST_LOG, value: warn}
            - {name: OMP_NUM_THREADS, value: "1"}
          resources:
            requests: {cpu: "1", memory: 1Gi}
          volumeMounts:
            - {name: tmp, mountPath: /tmp}   # the worker's start count (common/workers.py) survives a container restart
      volumes:
        - {name: tmp, emptyDir: {}}   # a pod's emptyDir outlives its containers; the image's /tmp does not
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: nmpc-demo
  labels: {app.kubernetes.io/name: nmpc-demo, app.kubernetes.io/part-of: hgcr}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: nmpc-demo}
  template:
    metadata:
      labels: {app.kubernetes.io/name: nmpc-demo, app.kubernetes.io/part-of: hgcr}
    spec:
      containers:
        - name: nmpc-demo
          image: hgcr:latest
          imagePullPolicy: IfNotPresent
          args: ["nmpc-demo"]
          env:
            - {name: ZENOH_CONNECT, value: "tcp/zenoh:7447"}
            - {name: HGCR_RUN, value: k8s}
            - {name: HGCR_TASK, value: diagonal-fold}
            - {name: HGCR_MODE, value: simple}
            - {name: HGCR_EPISODES, value: "0"}   # until stopped: a Deployment restarts a container that exits
            - {name: RUST_LOG, value: warn}
            - {name: OMP_NUM_THREADS, value: "1"}
          resources:
            requests: {cpu: "1", memory: 1Gi}
          volumeMounts:
            - {name: tmp, mountPath: /tmp}   # the worker's start count (common/workers.py) survives a container restart
      volumes:
        - {name: tmp, emptyDir: {}}   # a pod's emptyDir outlives its containers; the image's /tmp does not
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: evaluator          # the learner's policy from the held-out starts, live (docs/training.md)
  labels: {app.kubernetes.io/name: evaluator, app.kubernetes.io/part-of: hgcr}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: evaluator}
  template:
    metadata:
      labels: {app.kubernetes.io/name: evaluator, app.kubernetes.io/part-of: hgcr}
    spec:
      containers:
        - name: evaluator
          image: hgcr:latest
          imagePullPolicy: IfNotPresent
          args: ["evaluator"]
          env:
            - {name: ZENOH_CONNECT, value: "tcp/zenoh:7447"}
            - {name: HGCR_RUN, value: k8s}
            - {name: HGCR_TASK, value: diagonal-fold}
            - {name: HGCR_MODE, value: simple}
            - {name: HGCR_EVERY, value: "300"}
            - {name: RUST_LOG, value: warn}
            - {name: OMP_NUM_THREADS, value: "1"}
          resources:
            requests: {cpu: "1", memory: 1Gi}

# The learner and the recorder in one pod of a StatefulSet: the recorder writes every transition to
# MCAP on the `logs` volume, the learner catches up from those files after a restart and keeps its
# checkpoints on the `checkpoints` volume. One replica: there is one learner per run.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
  labels: {app.kubernetes.io/name: learner, app.kubernetes.io/part-of: hgcr}
spec:
  serviceName: learner
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: learner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: learner, app.kubernetes.io/part-of: hgcr}
    spec:
      terminationGracePeriodSeconds: 60
      containers:
        - name: recorder
          image: hgcr:latest          # `docker build -t <registry>/hgcr:<tag> .` and push; set it here
          imagePullPolicy: IfNotPresent
          args: ["recorder"]
          env:
            - {name: ZENOH_CONNECT, value: "tcp/zenoh:7447"}
            - {name: HGCR_RUN, value: k8s}
            - {name: HGCR_TASK, value: diagonal-fold}
            - {name: HGCR_MODE, value: simple}
            - {name: HGCR_OUT, value: /data/logs}
            - {name: RUST_LOG, value: warn}
            - {name: OMP_NUM_THREADS, value: "1"}
          volumeMounts:
            - {name: logs, mountPath: /data/logs}
          resources:
            requests: {cpu: 500m, memory: 512Mi}
        - name: learner
          image: hgcr:latest
          imagePullPolicy: IfNotPresent
          args: ["learner"]
          env:
            - {name: ZENOH_CONNECT, value: "tcp/zenoh:7447"}
            - {name: HGCR_RUN, value: k8s}
            - {name: HGCR_TASK, value: diagonal-fold}
            - {name: HGCR_MODE, value: simple}
            - {name: HGCR_ALGO, value: "1"}
            - {name: HGCR_CHECKPOINT_DIR, value: /data/checkpoints}
            - {name: HGCR_CATCH_UP, value: '["/data/logs"]'}
            - {name: HGCR_AWAIT_WORKERS, value: '["recorder"]'}
            - {name: HGCR_MIN_DEMOS, value: "10"}
            - {name: RUST_LOG, value: warn}
            - {name: OMP_NUM_THREADS, value: "1"}
          volumeMounts:
            - {name: checkpoints, mountPath: /data/checkpoints}
            - {name: logs, mountPath: /data/logs, readOnly: true}
          resources:
            requests: {cpu: "1", memory: 2Gi}
  volumeClaimTemplates:
    - metadata:
        name: checkpoints
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 1Gi}
    - metadata:
        name: logs
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 20Gi}

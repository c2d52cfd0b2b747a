# Kubernetes indexed Job: N pods, pod i runs `dtp annotate --shard i/N`.
# Assumes a ReadWriteMany volume `bdd` holding the videos, the list and the
# output directory, and an image with `dtp` on its PATH. Failed pods are
# retried per index; a retry resumes (finished videos are skipped).
apiVersion: batch/v1
kind: Job
metadata:
  name: dtp-annotate
spec:
  completionMode: Indexed
  completions: 8          # N: the number of shards
  parallelism: 8
  backoffLimitPerIndex: 2
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: annotate
          image: registry.example.com/dtp:latest
          command: ["sh", "-c"]
          args:
            - >-
              dtp annotate --videos /data/bdd/list.txt
              --out-dir /data/out/shard-$JOB_COMPLETION_INDEX
              --shard $JOB_COMPLETION_INDEX/8
              --detector yolov3:/data/weights/yolov3.safetensors
          volumeMounts:
            - { name: bdd, mountPath: /data }
          resources:
            limits: { nvidia.com/gpu: 1 }
      volumes:
        - name: bdd
          persistentVolumeClaim: { claimName: bdd }
---
# After the Job completes: one pod merges the shards.
apiVersion: batch/v1
kind: Job
metadata:
  name: dtp-annotate-merge
spec:
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: merge
          image: registry.example.com/dtp:latest
          command: ["sh", "-c"]
          args:
            - >-
              dtp annotate merge --videos /data/bdd/list.txt
              $(for i in $(seq 0 7); do printf -- '--out-dir /data/out/shard-%s ' $i; done)
              -o /data/out/merged
          volumeMounts:
            - { name: bdd, mountPath: /data }
      volumes:
        - name: bdd
          persistentVolumeClaim: { claimName: bdd }

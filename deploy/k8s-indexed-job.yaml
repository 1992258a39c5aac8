# A gam eval as a Kubernetes Indexed Job: pod K (JOB_COMPLETION_INDEX, 0-based) runs
# `gam eval --shard K+1/N` into its own directory on a shared volume; the merge Job
# below runs once every pod has succeeded:
#
#   kubectl apply -f deploy/k8s-indexed-job.yaml
#   kubectl wait --for=condition=complete job/gam-eval --timeout=6h
#   kubectl apply -f deploy/k8s-indexed-job.yaml -l step=merge   (or the second document alone)
#
# The image holds the gam binary on PATH; the volume `gam-runs` (ReadWriteMany) holds
# the run directories. N is `completions`, and the `4` in the command: keep them equal.
# A retried pod resumes its shard (finished episodes are kept).
apiVersion: batch/v1
kind: Job
metadata:
  name: gam-eval
  labels: {step: shards}
spec:
  completions: 4
  parallelism: 4
  completionMode: Indexed
  backoffLimitPerIndex: 2
  maxFailedIndexes: 0
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: gam
          image: registry.example.com/gam:latest
          resources: {requests: {cpu: "2", memory: 4Gi}}
          command: ["/bin/sh", "-c"]
          args:
            - |
              set -e
              k=$((JOB_COMPLETION_INDEX + 1)); n=4; out=/runs/eval-shards/$k-of-$n
              if [ -f "$out/run.json" ]; then
                exec gam eval --trials-id 20 --trials-ood 10 --seed 0 --shard $k/$n --resume "$out"
              fi
              exec gam eval --trials-id 20 --trials-ood 10 --seed 0 --shard $k/$n --out "$out"
          volumeMounts: [{name: runs, mountPath: /runs}]
      volumes:
        - name: runs
          persistentVolumeClaim: {claimName: gam-runs}
---
apiVersion: batch/v1
kind: Job
metadata:
  name: gam-eval-merge
  labels: {step: merge}
spec:
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: gam
          image: registry.example.com/gam:latest
          command: ["/bin/sh", "-c"]
          args: ["gam report --merge /runs/eval /runs/eval-shards/*-of-4"]
          volumeMounts: [{name: runs, mountPath: /runs}]
      volumes:
        - name: runs
          persistentVolumeClaim: {claimName: gam-runs}

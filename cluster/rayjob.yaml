# KubeRay RayJob: one MT-Dreamer run of the paper's best-two strategy `ac` at paper size.
# KubeRay >= 1.5.1 (authOptions), the NVIDIA device plugin, and a ReadWriteMany volume claim
# named mtd-runs (every pod mounts it at /mnt/runs: the driver, learner and replay shards all
# write into the run directory).
#
#   kubectl apply -f cluster/rayjob.yaml
#   kubectl logs -f job/mtd-ac-seed0             # the driver's start line and final table
#   kubectl delete rayjob mtd-ac-seed0
#
# For another strategy, seed or budget edit metadata.name and the entrypoint. Resources are
# sized for configs/paper.yaml's run section (checked by tests/test_cluster_files.py): the GPU
# group holds the learner (run.learner_cpus CPUs + 1 GPU, custom resource `learner`), the CPU
# group has room for the env actors (1 CPU each; SPREAD may put one on the GPU pod too) and
# both groups define `replay`, which the replay shards and the evaluator (0 CPUs, but replay
# memory and env steps) ask for under run.shard_resource=replay, so none lands on the head.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: mtd-ac-seed0
spec:
  entrypoint: >-
    python -m mtd.launch --strategy ac --config paper --set run.device=cuda
    --set run.shard_resource=replay --steps 200000 --seed 0 --logdir /mnt/runs/ac-seed0
    --no-progress
  # a stop through the dashboard (ray job stop) sends SIGTERM and SIGKILL 3 s later unless the
  # job's environment says otherwise: 300 s leave the learner its final checkpoint
  runtimeEnvYAML: |
    env_vars:
      RAY_JOB_STOP_WAIT_TIME_S: "300"
  submissionMode: K8sJobMode
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  backoffLimit: 0
  rayClusterSpec:
    rayVersion: "2.61.0"
    authOptions:
      mode: token
    headGroupSpec:
      rayStartParams:
        num-cpus: "0"                       # the driver; no `replay`: no shards either
        dashboard-host: "0.0.0.0"           # reached inside the cluster; token-protected
      template:
        spec:
          containers:
            - name: ray-head
              image: mtdreamer/mtd-cpu:0.1.0
              resources:
                requests: {cpu: "2", memory: 8Gi}
                limits: {cpu: "2", memory: 8Gi}
              volumeMounts:
                - {name: runs, mountPath: /mnt/runs}
                - {name: shm, mountPath: /dev/shm}   # the object store (64 MiB by default)
          volumes:
            - name: runs
              persistentVolumeClaim: {claimName: mtd-runs}
            - name: shm
              emptyDir: {medium: Memory, sizeLimit: 2Gi}
    workerGroupSpecs:
      - groupName: gpu-learner
        replicas: 1
        minReplicas: 1
        maxReplicas: 1
        rayStartParams:
          num-cpus: "4"
          resources: '"{\"learner\": 1, \"replay\": 100}"'
        template:
          spec:
            containers:
              - name: ray-worker
                image: mtdreamer/mtd-cuda:0.1.0
                resources:
                  requests: {cpu: "4", memory: 32Gi, nvidia.com/gpu: 1}
                  limits: {cpu: "4", memory: 32Gi, nvidia.com/gpu: 1}
                volumeMounts:
                  - {name: runs, mountPath: /mnt/runs}
                  - {name: shm, mountPath: /dev/shm}
            volumes:
              - name: runs
                persistentVolumeClaim: {claimName: mtd-runs}
              - name: shm
                emptyDir: {medium: Memory, sizeLimit: 8Gi}
      - groupName: cpu-env
        replicas: 1
        minReplicas: 1
        maxReplicas: 1
        rayStartParams:
          num-cpus: "4"
          resources: '"{\"replay\": 100}"'   # run.shard_resource: shards, evaluator
        template:
          spec:
            containers:
              - name: ray-worker
                image: mtdreamer/mtd-cpu:0.1.0
                resources:
                  requests: {cpu: "4", memory: 16Gi}
                  limits: {cpu: "4", memory: 16Gi}
                volumeMounts:
                  - {name: runs, mountPath: /mnt/runs}
                  - {name: shm, mountPath: /dev/shm}   # the shards build batches there
            volumes:
              - name: runs
                persistentVolumeClaim: {claimName: mtd-runs}
              - name: shm
                emptyDir: {medium: Memory, sizeLimit: 4Gi}

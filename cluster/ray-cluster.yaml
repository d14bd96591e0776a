# Ray cluster launcher config (AWS) for MT-Dreamer: the paper's sweep or single runs.
#
#   ray get-auth-token --generate                 # once: the token this cluster will use
#   ray up cluster/ray-cluster.yaml               # from the repository root
#   ray attach cluster/ray-cluster.yaml           # a shell on the head, then for example
#   python -m mtd.sweep --strategies nr,fc,cpa,aa,ac,all --seeds 3 --steps 200000 \
#       --set run.device=cuda --set run.shard_resource=replay --logdir /mnt/runs/sweep \
#       --address auto --parallel 6
#   (run.device=cuda: the learner asks for a GPU even before a gpu_worker is up, so the
#   autoscaler starts one; auto would take the CPU of a cluster with no GPU node yet.
#   run.shard_resource=replay: the shards and the evaluator ask for the workers' `replay`
#   resource; without it all the sweep's shards go to the head, the only node after ray up)
#   ray down cluster/ray-cluster.yaml
#
# Node types (a run of configs/paper.yaml asks for one GPU and run.learner_cpus CPUs for the
# learner, one CPU per env actor, and 0-CPU replay shards that still do the sampling work):
#   head       CPU 0, no `replay`: the drivers (mtd.launch / mtd.sweep) and coordinators only
#   gpu_worker 1 GPU, 8 CPUs, custom resource `learner: 1`; mtd.runtime puts the learner on a
#              node with the `learner` resource when the cluster has one (one learner per GPU)
#   cpu_worker 8 CPUs for env actors; both workers define `replay` for the shards and evaluator
# Every node mounts the same shared file system at /mnt/runs: a run directory is written by
# the driver (stats.jsonl, summary.json, tb/), the learner (checkpoints/) and the shards
# (replay/) on different nodes. Replace the EFS file system below with yours.
cluster_name: mt-dreamer
max_workers: 10
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  availability_zone: us-west-2a,us-west-2b
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

docker:
  image: mtdreamer/mtd-cpu:0.1.0          # docker/Dockerfile.cpu (see docker/README.md)
  container_name: ray_container
  pull_before_run: true
  run_options:
    - --ulimit nofile=65536:65536
    - -v /mnt/runs:/mnt/runs

available_node_types:
  head:
    resources: {CPU: 0}
    node_config:
      InstanceType: m6i.xlarge            # 4 vCPU, 16 GiB: drivers and the dashboard
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 100}
  gpu_worker:
    min_workers: 0
    max_workers: 6                        # one run per GPU: 6 runs of the sweep at once
    resources: {CPU: 8, GPU: 1, learner: 1, replay: 100}
    node_config:
      InstanceType: g5.2xlarge            # 8 vCPU, 32 GiB, 1 NVIDIA A10G (24 GiB)
      # Without an ImageId Ray 2.61 boots its default AMI, "AWS Deep Learning AMI (Ubuntu
      # 18.04) V71.0" (CUDA 11.2 and its driver): too old a driver for the CUDA build of
      # torch 2.13 in mtd-cuda, so the learner would find no usable GPU. Put here a current
      # GPU AMI of your region with an NVIDIA driver, Docker and the NVIDIA container
      # toolkit, e.g. the newest "Deep Learning Base OSS Nvidia Driver GPU AMI (Ubuntu
      # 22.04)" (cluster/README.md has the command that finds its id).
      ImageId: ami-REPLACE-ME
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200}
    docker:
      worker_image: mtdreamer/mtd-cuda:0.1.0   # docker/Dockerfile.cuda
  cpu_worker:
    min_workers: 0
    max_workers: 4
    resources: {CPU: 8, replay: 100}      # replay: run.shard_resource (shards, evaluator)
    node_config:
      InstanceType: m6i.2xlarge           # 8 vCPU, 32 GiB
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 100}

head_node_type: head

# The checkout you run `ray up` from replaces the project copy baked into the image. The
# token of `ray get-auth-token --generate` authenticates every node and your job submissions:
# `ray up` ships ~/.ray/auth_token itself (a mount of our own at another spelling of that path,
# /home/ray/.ray/auth_token, made Ray add its own too, and docker refused the two as a
# duplicate mount point). Git-ignored files (.peer's 210 MB, .whl, build output) stay home.
file_mounts:
  /home/ray/mtd: .
cluster_synced_files: []
file_mounts_sync_continuously: false
rsync_exclude:
  - .git
  - .venv
  - runs
  - "**/__pycache__"
rsync_filter:
  - .gitignore

# On the host, before the container starts: the shared run storage.
initialization_commands:
  - sudo mkdir -p /mnt/runs
  - >-
    mountpoint -q /mnt/runs || sudo mount -t nfs4
    -o nfsvers=4.1,rsize=1048576,wsize=1048576,hard,timeo=600,retrans=2,noresvport
    fs-REPLACE-ME.efs.us-west-2.amazonaws.com:/ /mnt/runs
  - sudo chmod 1777 /mnt/runs

# In the container: pick up the mounted checkout (dependencies are in the image).
setup_commands:
  - pip install --no-cache-dir --no-deps -e /home/ray/mtd
head_setup_commands:
  - pip install --no-cache-dir "boto3>=1.4.8"
worker_setup_commands: []

head_start_ray_commands:
  - ray stop
  - >-
    export RAY_AUTH_MODE=token; ulimit -n 65536; ray start --head --port=6379
    --object-manager-port=8076 --autoscaling-config=~/ray_bootstrap_config.yaml
    --dashboard-host=127.0.0.1
worker_start_ray_commands:
  - ray stop
  - >-
    export RAY_AUTH_MODE=token; ulimit -n 65536; ray start --address=$RAY_HEAD_IP:6379
    --object-manager-port=8076

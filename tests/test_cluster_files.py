"""cluster/ and docker/ checked without a cluster or a Docker engine: valid configs, an
entrypoint that mtd.launch accepts, resources that fit configs/paper.yaml, copied files that
exist, and image names that docker/README.md builds."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest
import yaml

from mtd import sweep
from mtd.config import load_config

ROOT = Path(__file__).resolve().parent.parent
CLUSTER = ROOT / "cluster"
DOCKER = ROOT / "docker"


def load(name: str):
    return yaml.safe_load((CLUSTER / name).read_text())


def built_images() -> dict[str, str]:
    """image name -> Dockerfile, from the `docker build -f ... -t ... .` lines of the README."""
    out = {}
    for line in (DOCKER / "README.md").read_text().splitlines():
        m = re.search(r"docker build -f (\S+) -t (\S+) \.\s*$", line)
        if m:
            out[m.group(2)] = m.group(1)
    return out


def cpu_quantity(text) -> float:
    text = str(text)
    return float(text[:-1]) / 1000 if text.endswith("m") else float(text)


# -- docker/ -----------------------------------------------------------------------------------

@pytest.mark.parametrize("dockerfile", ["Dockerfile.cpu", "Dockerfile.cuda"])
def test_dockerfiles_copy_only_files_that_exist_and_install_the_project(dockerfile):
    text = (DOCKER / dockerfile).read_text()
    copies = [line.split()[1:] for line in text.splitlines() if line.startswith("COPY ")]
    assert copies
    for args in copies:
        args = [a for a in args if not a.startswith("--")]
        *sources, dest = args
        for src in sources:
            assert (ROOT / src).exists(), f"{dockerfile} copies {src}, which does not exist"
    copied = {src for args in copies for src in args[:-1] if not src.startswith("--")}
    # Everything `pip install -e .` needs: pyproject, its readme, the package, the presets.
    assert {"pyproject.toml", "README.md", "mtd", "configs"} <= copied
    assert re.search(r"^RUN pip install --no-cache-dir -e \.$", text, re.M)
    assert "WORKDIR /home/ray/mtd" in text
    base = re.search(r"^ARG RAY_IMAGE=(\S+)$", text, re.M).group(1)
    flavour = "cpu" if dockerfile.endswith("cpu") else "gpu"
    assert re.fullmatch(rf"rayproject/ray:\d+\.\d+\.\d+-py3\d+-{flavour}", base)
    assert "FROM ${RAY_IMAGE}" in text


def test_cpu_image_takes_the_cpu_torch_wheel_and_both_pin_the_makefile_torch():
    cpu = (DOCKER / "Dockerfile.cpu").read_text()
    cuda = (DOCKER / "Dockerfile.cuda").read_text()
    assert "--index-url https://download.pytorch.org/whl/cpu" in cpu
    assert "whl/cpu" not in cuda
    pinned = re.search(r"TORCH_SPEC \?= torch==(\S+)", (ROOT / "Makefile").read_text()).group(1)
    for text in (cpu, cuda):
        assert f"ARG TORCH_VERSION={pinned}" in text


def test_docker_readme_builds_one_image_per_dockerfile():
    images = built_images()
    assert sorted(images.values()) == ["docker/Dockerfile.cpu", "docker/Dockerfile.cuda"]
    for dockerfile in images.values():
        assert (ROOT / dockerfile).is_file()


# -- cluster/ray-cluster.yaml ------------------------------------------------------------------

def test_launcher_config_is_valid_for_ray():
    from ray.autoscaler._private.util import prepare_config, validate_config

    cfg = load("ray-cluster.yaml")
    validate_config(cfg)
    validate_config(prepare_config(cfg))  # with the AWS defaults filled in, as `ray up` does
    for remote, local in cfg["file_mounts"].items():
        if not local.startswith("~"):
            assert (ROOT / local).exists(), f"file_mounts source {local} missing"


def test_launcher_leaves_the_token_mount_to_ray_and_syncs_no_ignored_files():
    """``ray up`` mounts ~/.ray/auth_token itself unless file_mounts has exactly that key: a
    mount of our own at /home/ray/.ray/auth_token (the same file in the container) made two,
    and docker refuses a duplicate mount point. The checkout's git-ignored files (.peer's
    210 MB of sheeprl, wheels) are not synced to every node."""
    from ray.autoscaler._private.auth_token import AUTH_TOKEN_REMOTE_PATH

    cfg = load("ray-cluster.yaml")
    assert not [r for r in cfg["file_mounts"] if r.rstrip("/").endswith(".ray/auth_token")]
    assert AUTH_TOKEN_REMOTE_PATH not in cfg["file_mounts"]  # ray up adds it
    assert ".gitignore" in cfg["rsync_filter"]
    ignored = (ROOT / ".gitignore").read_text().split()
    assert {".peer/", ".whl/"} <= set(ignored)


def test_dockerignore_keeps_caches_and_build_output_out_of_the_images():
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert {"**/__pycache__", ".venv", ".peer", ".whl", "runs"} <= set(ignored)


def test_launcher_resources_fit_the_paper_config():
    cfg = load("ray-cluster.yaml")
    paper = load_config("paper")
    r = paper.run
    types = cfg["available_node_types"]
    head = types[cfg["head_node_type"]]
    assert head["resources"].get("CPU") == 0 and not head["resources"].get("GPU")
    gpu = [t for name, t in types.items() if t["resources"].get("GPU", 0) >= 1]
    cpu = [t for name, t in types.items()
           if name != cfg["head_node_type"] and not t["resources"].get("GPU")]
    assert len(gpu) == 1 and cpu
    (gpu,) = gpu
    assert gpu["resources"]["learner"] >= 1 and gpu["resources"]["CPU"] >= r.learner_cpus
    # One CPU worker holds a run's env actors and gives each replay shard a core.
    assert max(t["resources"]["CPU"] for t in cpu) >= r.num_env_actors + r.num_shards
    # At full size, the sweep runs one run per GPU and the CPUs keep up with that.
    full = {"CPU": sum(t["resources"]["CPU"] * t["max_workers"] for t in [gpu, *cpu]),
            "GPU": gpu["resources"]["GPU"] * gpu["max_workers"],
            "learner": gpu["resources"]["learner"] * gpu["max_workers"]}
    assert sweep.parallel_from_resources(full, paper) == gpu["max_workers"]
    need = gpu["max_workers"] * (r.num_env_actors + r.num_shards + r.learner_cpus)
    assert full["CPU"] >= need
    assert cfg["max_workers"] >= gpu["max_workers"] + sum(t["max_workers"] for t in cpu)


def test_launcher_uses_the_images_docker_builds_and_shared_run_storage():
    cfg = load("ray-cluster.yaml")
    images = built_images()
    assert images[cfg["docker"]["image"]] == "docker/Dockerfile.cpu"
    gpu = next(t for t in cfg["available_node_types"].values()
               if t["resources"].get("GPU", 0) >= 1)
    assert images[gpu["docker"]["worker_image"]] == "docker/Dockerfile.cuda"
    assert "-v /mnt/runs:/mnt/runs" in cfg["docker"]["run_options"]
    start = " ".join(cfg["head_start_ray_commands"] + cfg["worker_start_ray_commands"])
    assert start.count("RAY_AUTH_MODE=token") == 2
    assert "--dashboard-host=127.0.0.1" in start


def test_gpu_nodes_do_not_boot_rays_default_ami_and_the_readme_names_every_placeholder():
    """Ray's default AMI (a 2023 Deep Learning AMI with CUDA 11.2's driver) cannot run the CUDA
    build of torch 2.13: the GPU worker names its own, a placeholder the README says to fill."""
    cfg = load("ray-cluster.yaml")
    gpus = [t for t in cfg["available_node_types"].values() if t["resources"].get("GPU", 0)]
    # Ray takes a missing, empty or "latest_dlami" ImageId as its default AMI (its
    # aws/config.py DEFAULT_AMI, which needs boto3 to import)
    assert gpus and all(str(t["node_config"].get("ImageId", "")).startswith("ami-")
                        for t in gpus)
    text = (CLUSTER / "ray-cluster.yaml").read_text()
    placeholders = set(re.findall(r"\b[\w-]*REPLACE-ME\b", text))
    assert placeholders == {"fs-REPLACE-ME", "ami-REPLACE-ME"}
    readme = (CLUSTER / "README.md").read_text()
    assert all(f"`{p}`" in readme for p in placeholders)


# -- cluster/rayjob.yaml -----------------------------------------------------------------------

def entrypoint_args() -> list[str]:
    job = load("rayjob.yaml")
    argv = shlex.split(job["spec"]["entrypoint"])
    assert argv[:3] == ["python", "-m", "mtd.launch"], argv
    return argv[3:]


def option(args: list[str], name: str, default=None):
    return args[args.index(name) + 1] if name in args else default


def test_rayjob_is_a_kuberay_job_that_runs_mtd_launch():
    job = load("rayjob.yaml")
    assert job["apiVersion"] == "ray.io/v1" and job["kind"] == "RayJob"
    spec = job["spec"]
    assert spec["shutdownAfterJobFinishes"] is True
    assert spec["rayClusterSpec"]["authOptions"] == {"mode": "token"}
    # a stop leaves the learner time for its final checkpoint (Ray's default: SIGKILL at 3 s)
    runtime_env = yaml.safe_load(spec["runtimeEnvYAML"])
    assert int(runtime_env["env_vars"]["RAY_JOB_STOP_WAIT_TIME_S"]) >= 120
    args = entrypoint_args()
    try:
        from mtd import launch
    except ImportError:  # the runtime is not in this checkout: read the documented flags
        launch = None
    if launch is not None:
        parsed = launch.parse_args(args)  # argparse exits on an unknown flag
        assert parsed.strategy == "ac" and parsed.config == "paper"
    from mtd.replay import parse_strategy

    parse_strategy(option(args, "--strategy"))
    cfg = load_config(option(args, "--config"), [v for k, v in zip(args, args[1:])
                                                  if k == "--set"])
    assert int(option(args, "--steps")) > cfg.replay.prefill
    assert option(args, "--logdir").startswith("/mnt/runs/")


def rayjob_groups():
    spec = load("rayjob.yaml")["spec"]["rayClusterSpec"]
    head = spec["headGroupSpec"]
    return spec, head, spec["workerGroupSpecs"]


def container(group) -> dict:
    (c,) = group["template"]["spec"]["containers"]
    return c


def custom_resources(group) -> dict:
    text = group["rayStartParams"].get("resources")
    if not text:
        return {}
    return json.loads(text.strip('"').replace('\\"', '"'))


def test_rayjob_resources_fit_the_entrypoint_config():
    args = entrypoint_args()
    cfg = load_config(option(args, "--config"), [v for k, v in zip(args, args[1:])
                                                  if k == "--set"])
    r = cfg.run
    spec, head, workers = rayjob_groups()
    assert head["rayStartParams"]["num-cpus"] == "0"
    gpu = [g for g in workers if "nvidia.com/gpu" in container(g)["resources"]["limits"]]
    cpu = [g for g in workers if g not in gpu]
    assert len(gpu) == 1 and cpu
    (gpu,) = gpu
    for g in workers:  # Ray's CPU count is the pod's CPU limit
        limits = container(g)["resources"]["limits"]
        assert float(g["rayStartParams"]["num-cpus"]) == cpu_quantity(limits["cpu"])
        assert g["replicas"] >= g["minReplicas"] >= 1
    assert int(container(gpu)["resources"]["limits"]["nvidia.com/gpu"]) >= 1
    assert custom_resources(gpu).get("learner", 0) >= 1
    assert float(gpu["rayStartParams"]["num-cpus"]) >= r.learner_cpus
    cpu_total = sum(float(g["rayStartParams"]["num-cpus"]) * g["replicas"] for g in cpu)
    assert cpu_total >= r.num_env_actors + r.num_shards


def test_rayjob_images_and_volumes():
    images = built_images()
    spec, head, workers = rayjob_groups()
    assert images[container(head)["image"]] == "docker/Dockerfile.cpu"
    for g in workers:
        gpu = "nvidia.com/gpu" in container(g)["resources"]["limits"]
        want = "docker/Dockerfile.cuda" if gpu else "docker/Dockerfile.cpu"
        assert images[container(g)["image"]] == want
    pvc = load("runs-pvc.yaml")
    assert pvc["kind"] == "PersistentVolumeClaim" and "ReadWriteMany" in pvc["spec"]["accessModes"]
    for g in [head, *workers]:
        mounts = {m["mountPath"]: m["name"] for m in container(g)["volumeMounts"]}
        vols = {v["name"]: v for v in g["template"]["spec"]["volumes"]}
        assert vols[mounts["/mnt/runs"]]["persistentVolumeClaim"]["claimName"] == \
            pvc["metadata"]["name"]
        # Ray's object store lives in /dev/shm: Kubernetes gives a pod 64 MiB there unless a
        # memory volume is mounted (the head and CPU pods had none)
        assert vols[mounts["/dev/shm"]]["emptyDir"]["medium"] == "Memory"
    # The cluster's Ray is the images' Ray.
    base = re.search(r"ARG RAY_IMAGE=rayproject/ray:(\d+\.\d+\.\d+)",
                     (DOCKER / "Dockerfile.cpu").read_text()).group(1)
    assert spec["rayVersion"] == base
    pinned = re.search(r'"ray\[default\]==(\d+\.\d+\.\d+)"',
                       (ROOT / "pyproject.toml").read_text())
    assert pinned and pinned.group(1) == base  # jobs are submitted from the project's Ray


def test_gpu_runs_ask_for_a_gpu_before_a_gpu_node_is_up():
    """On the launcher cluster no gpu_worker is up after `ray up` (min_workers 0): the learner
    must ask for a GPU itself (run.device=cuda) for the autoscaler to start one, and every
    paper-size command in cluster/ and the README says so (with device auto it took the CPU
    of the head-only cluster and trained there)."""
    from mtd.runtime.driver import learner_options

    head_only = {"CPU": 0.0}  # what cluster_resources() shows right after `ray up`
    cuda = load_config("paper", ["run.device=cuda"]).run
    auto = load_config("paper").run
    assert learner_options(cuda, head_only)["num_gpus"] == 1
    assert learner_options(auto, head_only)["num_gpus"] == 0  # why cuda must be asked for
    assert learner_options(auto, {"CPU": 8.0, "GPU": 1.0, "learner": 1.0}) == {
        "num_cpus": auto.learner_cpus, "num_gpus": 1, "max_restarts": -1,
        "max_task_retries": -1, "resources": {"learner": 1}}
    assert load("ray-cluster.yaml")["available_node_types"]["gpu_worker"]["min_workers"] == 0
    texts = [(CLUSTER / n).read_text() for n in ("README.md", "ray-cluster.yaml", "rayjob.yaml")]
    texts.append((ROOT / "README.md").read_text())
    commands = [c for text in texts for c in re.split(r"\n\s*\n", text)
                if re.search(r"mtd\.(launch|sweep) .*(--config paper|--strategies)", c, re.S)
                and "/mnt/runs" in c]
    assert len(commands) >= 4
    for command in commands:
        for line in re.findall(r"python -m mtd\.(?:launch|sweep)(?:[^\n]*\\\n)*[^\n]*", command):
            assert "run.device=cuda" in line, line
    assert "run.device=cuda" in " ".join(entrypoint_args())


def test_replay_shards_and_the_evaluator_stay_off_the_0_cpu_head():
    """They ask for no CPU, so Ray placed them on any node: right after `ray up` the head is
    the only one, and every shard of a 6-run sweep went there. On the clusters here the
    workers define `replay`, the head does not, and every command asks for it."""
    from mtd.runtime.driver import placement_options

    assert placement_options(load_config("paper").run) == {}  # plain clusters, laptops
    run = load_config("paper", ["run.shard_resource=replay"]).run
    assert placement_options(run) == {"resources": {"replay": 0.01}}
    from mtd.runtime.driver import placement_warnings

    (warning,) = placement_warnings(run, {"CPU": 8.0})  # right after ray up: no worker yet
    assert "no node defines the resource run.shard_resource names ('replay')" in warning
    assert placement_warnings(run, {"CPU": 8.0, "replay": 100.0}) == []
    cfg = load("ray-cluster.yaml")
    types = cfg["available_node_types"]
    assert "replay" not in types[cfg["head_node_type"]]["resources"]
    workers = [t for name, t in types.items() if name != cfg["head_node_type"]]
    assert workers and all(t["resources"].get("replay", 0) >= 1 for t in workers)
    _, head, groups = rayjob_groups()
    assert "replay" not in custom_resources(head)
    assert all(custom_resources(g).get("replay", 0) >= 1 for g in groups)
    assert "run.shard_resource=replay" in " ".join(entrypoint_args())
    texts = [(CLUSTER / n).read_text() for n in ("README.md", "ray-cluster.yaml")]
    lines = [line for text in texts for line in re.findall(
        r"python -m mtd\.(?:launch|sweep)(?:[^\n]*\\\n)*[^\n]*", text) if "/mnt/runs" in line]
    assert len(lines) >= 4
    for line in lines:
        assert "run.shard_resource=replay" in line, line

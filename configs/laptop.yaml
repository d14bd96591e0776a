# A small MT-Dreamer that trains at a useful rate on a 2-core laptop CPU (bf16 autocast).
# Same structure as configs/paper.yaml; everything not listed keeps the paper's value.
model:
  deter: 256
  hidden: 256
  stoch: 16
  classes: 16
  cnn_depth: 16
  mlp_layers: 2
  mlp_units: 128
replay:
  capacity: 200000
  batch: 8
  length: 32
  prefill: 2000
run:
  train_every: 10
  num_env_actors: 1
  envs_per_actor: 4
  num_shards: 1
  learner_cpus: 1
  # Two torch threads on the learner's one reserved CPU: the env actor waits for the
  # learner most of the time (train_every 10), so the overlap costs little, and on 2 cores
  # `make demo` took 335 s with two threads against 436 s with one (2026-12-13, docs/model.md
  # item 25). Ray still reserves 1 + 1 CPUs, so the preset fits a 2-core `ray start`.
  learner_threads: 2
  broadcast_every: 10
  checkpoint_every: 200
  log_every: 20

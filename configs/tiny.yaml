# configs/test.yaml on the tiny multi-task grid world (mtd.envs.TinyMultiTask): 4 "touch
# object j" tasks in a 3 x 3 room, 10-step episodes, 32 x 32 images. Used by the learning
# proof (tests/test_learning.py) and `python -m mtd.bench strategies`.
base: test
env:
  kind: tiny
  tiny_tasks: 4
  tiny_grid: 3
  length: 10
  size: [32, 32]
model:
  encoder_kernels: [4, 4, 4]   # 32 -> 15 -> 6 -> 2, DreamerV2's shapes one layer shorter
  decoder_kernels: [5, 6, 6]   # 1 -> 5 -> 14 -> 32
behavior:
  discount: 0.9        # episodes last 10 steps; values bounded by ~10 rewards
  actor_entropy: 1.0e-2
loss:
  task_scale: 5.0      # the image never shows the task: the latent must carry the label
  kl_free: 1.0
replay:
  batch: 32
  length: 8
  prioritize_ends: false  # 11-entry episodes, L 8: DreamerV2's weighting would put 9 of 12
                          # shares on the last of 4 starts; uniform windows, as measured
run:
  train_every: 2

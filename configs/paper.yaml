# DreamerV2's Crafter settings (danijar/dreamerv2 configs.yaml: defaults + crafter), the
# table in design section 7. This is the size of the paper's runs; it needs a GPU.
env:
  kind: crafter
  length: 10000
  health_reward: 0.1
  area: [64, 64]
  size: [64, 64]
model:
  deter: 1024          # RSSM deter 1024
  hidden: 1024         # RSSM hidden 1024
  stoch: 32            # 32 x 32 discrete
  classes: 32
  act: elu
  norm: layer
  cnn_depth: 48
  encoder_kernels: [4, 4, 4, 4]
  decoder_kernels: [5, 5, 6, 6]
  mlp_layers: 4        # reward / continue / task / actor / critic MLP 4 x 400
  mlp_units: 400
loss:
  kl_balance: 0.8
  kl_free: 0.0
  kl_scale: 1.0
optim:
  model_lr: 1.0e-4
  actor_lr: 1.0e-4
  critic_lr: 1.0e-4
  eps: 1.0e-5          # TensorFlow's "epsilon hat", as DreamerV2 (mtd.model.agent.tf_adam_eps)
  grad_clip: 100.0
  weight_decay: 1.0e-6
behavior:
  discount: 0.999
  lambda_: 0.95
  horizon: 15
  actor_entropy: 3.0e-3
  actor_grad: reinforce
  slow_target_every: 100
  reward_transform: tanh
replay:
  capacity: 2000000
  batch: 16
  length: 50
  prefill: 10000
  prioritize_ends: true  # DreamerV2's window weighting (its default, kept by the Crafter config)
run:
  train_every: 5
  precision: auto      # 16-bit mixed: bf16 on CPUs with AMX / AVX-512-BF16, bf16/fp16 on CUDA
  envs_per_actor: 8    # one policy call per 8 envs: ~450 env steps/s per actor core at this
                       # size (4 envs: ~300; docs/benchmarks.md, system)

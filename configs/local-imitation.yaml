# Network of the size-free learned planner, models/local-planner.zip (models/README.md):
#   covrl imitate --observation local --sizes 9,12,16,24 --config configs/local-imitation.yaml ...
# The `local` observation (agents/local_window.py) already holds the distance to the frontier,
# so no feature layer is needed: a plain MLP reads the same 1488 values on every grid size.
# The PPO settings are those of configs/imitation.yaml, for a fine-tuning phase that may follow.
n_steps: 256
batch_size: 512
n_epochs: 4
learning_rate: 0.0001
gamma: 0.99
gae_lambda: 0.95
clip_range: 0.1
normalize_advantage: true
ent_coef: 0.001
vf_coef: 0.5
max_grad_norm: 0.5
policy_kwargs:
  net_arch: [256, 256]

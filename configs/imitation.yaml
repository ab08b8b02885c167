# Network of the shipped imitation planner, models/imitation-planner.zip (models/README.md):
#   covrl imitate --config configs/imitation.yaml ...    (DAgger on the rollout planner)
# and the MaskablePPO phase that may follow it on the paper's reward:
#   covrl train --resume runs/NAME/model.zip --steps N
# That phase starts from a policy that already plays well, so it takes small steps: a lower
# learning rate, a tighter clip and little entropy bonus. (Tried once for 600k steps, it did not
# improve the policy: models/README.md.)
n_steps: 256              # 16 envs x 256 = 4096 steps per rollout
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
  features_extractor_class: frontier_distance   # + the distance field to the frontier (trainer/networks.py)

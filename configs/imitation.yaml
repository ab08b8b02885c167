# Hyperparameters of the shipped imitation planner (models/README.md):
#   covrl imitate --config configs/imitation.yaml ...   (the network, and the PPO phase below)
#   covrl train --resume runs/NAME/model.zip --steps N  (MaskablePPO on the paper's reward)
# The network is the beyond-paper one; the PPO phase starts from a policy that already plays
# well, so it takes small steps: a lower learning rate, a tighter clip and little entropy bonus.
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
  net_arch: [256, 256]    # the egocentric window has 3 x 17 x 17 = 867 inputs

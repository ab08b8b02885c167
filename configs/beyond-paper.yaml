# Hyperparameters of the shipped beyond-the-paper planner (models/README.md):
#   covrl train --algo maskable_ppo --observation egocentric --obstacles 0-10 \
#               --n-envs 16 --steps 6000000 --config configs/beyond-paper.yaml --seed 0
# (the shipped one ran to 3M steps, then was resumed to 6M: models/README.md has both commands)
# The paper's Table 2 is the base; what changes, and why:
n_steps: 256              # 16 envs x 256 = 4096 steps per rollout (the paper: 1 env x 2048)
batch_size: 512           # larger minibatches: fewer, cheaper gradient steps on 2 CPU cores
n_epochs: 4
learning_rate: 0.0003
gamma: 0.99
gae_lambda: 0.95
clip_range: 0.2
normalize_advantage: true
ent_coef: 0.01            # more exploration than the paper's 0.001: the mask already removes collisions
vf_coef: 0.5              # SB3's default; the paper's 0.05 slows the critic
max_grad_norm: 0.5
policy_kwargs:
  net_arch: [256, 256]    # the egocentric window has 3 x 17 x 17 = 867 inputs

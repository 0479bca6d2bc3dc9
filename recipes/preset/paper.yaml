# @package _global_
# The paper's scale (Hu et al. 2023): 224 px images, 50 epochs, Adam lr 1e-4, γ = 1, N_V = 2,
# 12 behaviour missions per site (protocol=transfer: 6 in each of two training worlds). Hours on a CPU; meant for a GPU.
num_seeds: 3
site:
  behaviour_missions: 12
  validation_missions: 2
  test_missions: 3
worlds:
  train: 2
env:
  camera_size: 224
  map_size: 224
  max_steps: 600
data:
  train_episodes: 6
  validation_episodes: 2
  test_episodes: 3
  gamma: 1.0
model:
  hidden: 256
  members: 2
train:
  epochs: 50
  patience: 10
  batch_size: 32
  lr: 1.0e-4
regret:
  per_episode: 8
  rollouts: 8
  horizon: 120
closed_loop:
  steps: 600

# Off-policy selection of exploration policies: `python recipes/ope_exploration.py [key=value ...]`.
# The default (corridor, 12 behaviour episodes, 6 candidate policies × 48 truth rollouts, 9 estimators) took 47 min on a 2-core CPU
# shared with two other jobs (2026-12-17): simulation and truth 694 s, the estimators the rest.
env_name: corridor
env:                   # as opere_mc_td's defaults
  camera_size: 32
  map_size: 32
  max_steps: 100
seed: 0                # run 0's training worlds (opere_mc_td's world splits)
worlds: 4              # training worlds the behaviour episodes run in
episodes_per_world: 3  # behaviour episodes per world (BehaviourPolicy: weights drawn per episode)
truth_rollouts: 4      # closed-loop rollouts of each candidate from each logged start state: its true value
processes: 2           # rollout worker processes
gamma: 0.99

methods: [is, wis, pdis, wpdis, dr, wdr, fqe, dualdice, bestdice]  # dr, wdr: around an FQE model of each candidate
neural:                # FQE and DICE networks on the candidate features
  steps: 1500
  batch_size: 128
  hidden: 64
n_bootstrap: 200
confidence: 0.95
k: 1                   # regret@k
threshold: null        # deployment threshold of the Type I/II errors; null: the median true value
progress: true
output_dir: outputs/ope_exploration/${now:%Y-%m-%d_%H-%M-%S}

hydra:
  run:
    dir: ${output_dir}
  output_subdir: null

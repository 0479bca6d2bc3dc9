# OPE and off-policy selection on a gymnasium toy-text env: `python recipes/ope_gym.py [key=value ...]`.
# The default (FrozenLake 4x4, slippery) runs in about a minute on a 2-core CPU.
env:
  name: FrozenLake-v1
  kwargs: {map_name: 4x4, is_slippery: true}
  max_steps: null        # time limit; null: the env's registered one (FrozenLake: 100)

seed: 0
num_envs: 4              # environments in the collector's SerialEnv
frames: 40000            # behaviour steps collected
frames_per_batch: 4000
gamma: 0.95

behaviour_greedy: 0.5    # behaviour policy: 0.5 greedy(Q*) + 0.5 uniform
target_greedy: [0.0, 0.25, 0.6, 0.8, 0.95]   # the candidate target policies, ranked by every method

methods: [is, wis, pdis, wpdis, dr, wdr, fqe, dualdice, bestdice]
n_bootstrap: 200
confidence: 0.95
k: 1                     # regret@k
threshold: null          # deployment threshold of the Type I/II errors; null: the median true value
threads: 1
output_dir: outputs/ope_gym/${now:%Y-%m-%d_%H-%M-%S}

hydra:
  run:
    dir: ${output_dir}
  output_subdir: null

# How much can any state value gain over a time-only one? `python recipes/value_headroom.py [key=value ...]`.
# The default (four environments, 6 worlds each, 2880 rollouts) took 49 min with processes=1 on a 2-core CPU shared with
# three other jobs (2026-12-17); the rollouts dominate and spread over `processes`.
envs: [corridor, room, mine, cave]
seed: 0              # run 0's validation worlds (opere_mc_td's world splits): never a test world
worlds: 6            # validation worlds per environment, one target-policy episode each
stride: 5            # a state every this many steps of each episode
rollouts: 6          # further target-policy rollouts from each state (>= 2)
processes: 2         # rollout worker processes
gamma: 1.0
env:                 # as opere_mc_td's defaults
  camera_size: 32
  map_size: 32
  max_steps: 100
progress: true
output_dir: outputs/value_headroom/${now:%Y-%m-%d_%H-%M-%S}

hydra:
  run:
    dir: ${output_dir}
  output_subdir: null

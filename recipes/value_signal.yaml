# What the observations explain beyond time, by number of training worlds: `python recipes/value_signal.py [key=value ...]`.
envs: [corridor, mine, kth]  # kth: the real floor plans of `plans`, left out in turn (skipped where absent)
seed: 50             # run 50's block of world seeds (no other recipe's default touches it): training worlds from its start, test worlds from its end
train_worlds: 300    # one behaviour-policy episode each
subsets: [25, 100, 300]  # the predictors are fitted on the first n training worlds for each n
test_worlds: 40
test_episodes: 2     # target-policy episodes per test world
folds: 10            # the ridge strength is cross-validated over this many folds of training episodes
n_bootstrap: 2000
processes: 2         # simulation worker processes
plans:
  folder: null       # null: floorplans/kth in the project's shared data beside the checkout ($OPERE_SHARED_DATA overrides)
  names: [50010535_PLAN1, 50052748, 50052749, 50052750, 50052751, 50052752, 50052753, 50052754]
  subsets: [10, 40]  # behaviour episodes per training plan (each from its own start pose) the predictors are fitted on
  test_starts: 10    # target-policy episodes per held-out plan (each from its own start pose)
  folds: 4           # the plans in this many groups (plan i in group i mod folds); each group held out once
gamma: 1.0
env:                 # as opere_mc_td's defaults
  camera_size: 32
  map_size: 32
  max_steps: 100
progress: true
output_dir: outputs/value_signal/${now:%Y-%m-%d_%H-%M-%S}

hydra:
  run:
    dir: ${output_dir}
  output_subdir: null

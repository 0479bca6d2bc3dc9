# OPERE end to end on the procedural worlds: `python recipes/opere_mc_td.py [key=value ...]`.
# protocol=site (the default, the paper's): 3 sites x 4 environments, each site learnt from its own 12 behaviour
# missions. The full default took 30 min on the project's 2-core CPU (commit 8cb5df9; 25-47 min over the days of that
# host), 4-6 min per (environment, site) run, two at a time (see docs/report.md).
# protocol=transfer took 15.1 min (113-210 s per run, commit 8cb5df9). `preset=paper` is the paper's scale.
defaults:
  - _self_
  - preset: default

protocol: site       # site: the paper's repeated exploration, a value learns each site from its earlier missions;
                     # transfer: training, validation and test worlds disjoint, plus a KTH floor plan (a building never seen)
envs: [corridor, room, mine, cave]
seed: 0              # base seed: run i uses seed + i (at a site: run i's site)
num_seeds: 3         # runs per environment (sites); tables give [mean, std] over them and 95 % bootstrap intervals over runs and test missions
workers: 2           # (environment, seed) runs in parallel processes
threads: 1           # torch CPU threads per run (online steps always run on one)
device: cpu          # cpu, cuda or auto (CUDA where available): training, predictions and the online adapter
output_dir: outputs/opere_mc_td/${now:%Y-%m-%d_%H-%M-%S}
ground_truth: episode  # episode: per-state MC return of the test episode (the paper's); rollouts: also rollout values
progress: true

site:                # protocol=site: one site (a procedural world, opere_rl.envs.sites.SITE_SPECS) per run
  behaviour_missions: 12   # training: behaviour-policy missions from the site's start (the paper: 10-15)
  validation_missions: 2   # target-policy missions choosing epochs and the online setting
  test_missions: 4         # target-policy missions for every reported number (seeds of their own)
  closed_loop_missions: 4  # closed-loop missions per planner from the site's start (seeds of their own)
  starts: fixed            # fixed: every mission from the site's one start pose; random: a start drawn per mission
  budget: null             # decision steps per mission (null: the site's own, 100 = 50 s)

worlds:              # protocol=transfer: procedural worlds per run (world seeds, disjoint across splits and runs)
  train: 4           # behaviour episodes are simulated in each
  validation: 1      # every tunable setting (epochs, online lr) is chosen here
  test: 1            # never seen before the final evaluation; the first also hosts regret and closed loop

kth:                 # protocol=transfer: a real floor plan per run, a separate test set (skipped where the data folder is absent)
  folder: null       # null: floorplans/kth in the project's shared data beside the checkout ($OPERE_SHARED_DATA overrides)
  plans: [50052749, 50052750, 50052751, 50052752]
  episodes: 1

env:
  camera_size: 32
  map_size: 32
  max_steps: 100     # protocol=transfer: steps of 0.5 s per simulated episode

data:                     # *_episodes: protocol=transfer
  train_episodes: 1       # behaviour-policy episodes per training world
  validation_episodes: 1  # target-policy episodes per validation world
  test_episodes: 2        # target-policy episodes per test world
  gamma: 1.0

model:
  hidden: 128
  members: 2         # N_V, the ensemble size
  pretrained: false  # true: torchvision ImageNet weights from the local torch cache
  time_left: true    # finite-horizon value b(τ) + image residual (false: the paper's image-only network)

train:
  epochs: 6          # at most: the epoch with the lowest validation NRMSE is kept (Ours, single network)
  patience: 2        # stop once this many epochs in a row do not beat the best validation NRMSE
  batch_size: 32
  lr: 1.0e-3
  weight_decay: 0.0  # Adam's L2 penalty on every trained parameter
  image_shift: 2     # DrQ's random shift of every training batch's images by up to this many pixels (0: none). Chosen on
                     # probe sites 5 and 6 (no run's site; recipes/site_missions.py counts=[12] train.patience=null):
                     # Ours' validation-chosen test gain over Time-only +3.2 % with 2, +2.8 % with 4, -0.5 % with 0

online:              # every lr × trainable × anchor × lmbda is tried on the validation worlds; the lowest NRMSE is used
  min_gain: 0.05     # ... but adaptation only where it beats none by this relative margin (fixed a priori, not tuned)
  lr: [0.0, 1.0e-4, 1.0e-3]  # Adam (0: no adaptation)
  trainable: [all, head]     # all parameters, or only the members' MLP heads (encoders frozen)
  anchor: [0.0]              # L2 pull back to the offline weights
  lmbda: [0.0, 0.9]          # 0: TD(0) on each new transition; > 0: TD(λ) over the latest `window` transitions
  window: 4          # transitions per TD(λ) update (the newest last): one pass, ~1.6x a TD(0) step (docs/benchmarks.md)
  updates_per_step: 1

baselines:
  gamma: ${data.gamma}
  is_weights: self_normalised  # IS targets: self_normalised (WPDIS: each cumulative weight over its mean across the
                     # missions); clipped: is_clip, is_weight_clip. Chosen a priori on probe sites 5 and 6 (no run's site):
                     # b(τ) alone 0.077-0.197 NRMSE against 0.150-0.412 clipped, in 8 of 8 (environment, site) cells
  is_clip: 5.0       # is_weights=clipped: each importance ratio ρ_t clipped here
  is_weight_clip: 10.0  # is_weights=clipped: each cumulative weight Π ρ clipped here (fixed a priori, not tuned)
  bc_epochs: 20      # behaviour cloning of π_B for IS (candidate features only: cheap)
  bc_lr: 1.0e-2
  is_network: finite_horizon  # IS's value network: Ours' (b(τ) + image residual, same encoders and budget); image_only: the paper's
  fqe_epochs: null   # FQE's gradient budget in epochs (train.batch_size, train.lr), a hard target copy after each; null: train.epochs, Ours' budget
  fqe_sweeps: null   # FQE's b(τ): backward-induction sweeps at each copy (arithmetic on one forward pass: no gradients); null: one per step of the mission budget (site.budget; env.max_steps under protocol=transfer)
  dice: primal       # the per-state DICE column and planner: primal-regularised (α_Q = 1, α_ζ = 0, no λ: its ν is Q^π); bestdice: the policy-value setting, whose ν is not a value

regret:
  per_episode: 4     # evenly spaced branching steps examined per test episode
  rollouts: 8        # expert: rollouts of the target policy per candidate
  horizon: 15        # expert: steps per rollout
  min_margin: 0.02   # keep decisions where the expert's best beats the runner-up by this fraction
  gamma: ${data.gamma}
  processes: 1

closed_loop:
  steps: 60          # protocol=transfer: mission length (steps of 0.5 s), the same for every planner (at a site: its budget)
  hysteresis: 0.1    # learned planners keep their goal unless another scores this × the std of their own values on the training states higher (fixed a priori, not tuned)
  replan_every: 4    # learned planners reconsider a goal they still pursue every this many cycles (2 m of driving; fixed a priori, not tuned)

rollouts:            # only with ground_truth=rollouts
  stride: 10
  n: 4
  processes: 2

hydra:
  run:
    dir: ${output_dir}
  job:
    chdir: false
  output_subdir: .hydra

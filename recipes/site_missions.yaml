# What more earlier missions at a site buy the value: `python recipes/site_missions.py [key=value ...]`.
# Every setting is opere_mc_td.yaml's default (the same network, budget, early stopping, site sizes and mission
# seeds) but the ones below.
defaults:
  - opere_mc_td
  - _self_

counts: [12, 24, 48]  # Ours and the image-free baselines are fitted on the first n behaviour missions of each site
seed: 5               # probe sites 5 and 6: no reported run's site (opere_mc_td reports sites 0-2)
num_seeds: 2          # sites per environment (a verdict needs 2)
site:
  test_missions: 8    # target-policy test missions per site (the default's 4, doubled for tighter intervals)
output_dir: outputs/site_missions/${now:%Y-%m-%d_%H-%M-%S}

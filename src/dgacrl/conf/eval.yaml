# `dgacrl eval run=DIR episodes=50 seed=S`: the final policy of a finished run on evaluation seeds S..
defaults:
  - eval_schema
  - _self_

run: ???
episodes: 50
seed: 2000000   # first evaluation seed; must be >= 1,000,000 (disjoint from all training seeds)
threads: 1
workers: null   # evaluation worker processes, one torch thread each (null: the usable cores)

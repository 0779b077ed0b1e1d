protocol_key: e6c8e311acaf345c
name: paper
protocol:
  pretrain_rounds: 20
  pretrain_test_every: 5
  epochs: 30
  rounds_per_epoch: 20
  test_episodes: 10
  updates_per_step: {}
  set: {}
  heldout_episodes: 50
demos:
  seed: 0
  nmpc_attempts:
    diagonal-fold: 1.5
    axis-fold: 1.5
    flatten: 2.0
  nmpc: {}
blocks:
- algos:
  - 1
  - 8
  tasks:
  - diagonal-fold
  modes:
  - simple
  - challenging
  demo_episodes:
  - 20
  sources:
  - nmpc
  seeds:
  - 0
  - 1
  - 2
  engines:
  - pybullet
- algos:
  - 1
  - 8
  tasks:
  - axis-fold
  modes:
  - simple
  - challenging
  demo_episodes:
  - 100
  sources:
  - nmpc
  seeds:
  - 0
  - 1
  - 2
  engines:
  - pybullet
- algos:
  - 1
  - 8
  tasks:
  - flatten
  modes:
  - simple
  - challenging
  demo_episodes:
  - 100
  sources:
  - nmpc
  seeds:
  - 0
  - 1
  - 2
  engines:
  - pybullet
- algos:
  - 1
  - 2
  - 3
  - 4
  - 5
  - 6
  - 7
  - 8
  tasks:
  - diagonal-fold
  modes:
  - simple
  demo_episodes:
  - 20
  sources:
  - nmpc
  seeds:
  - 0
  - 1
  - 2
  engines:
  - pybullet
- algos:
  - 1
  - 2
  - 3
  - 4
  - 5
  - 6
  - 7
  - 8
  tasks:
  - axis-fold
  modes:
  - simple
  demo_episodes:
  - 100
  sources:
  - nmpc
  seeds:
  - 0
  - 1
  - 2
  engines:
  - pybullet
- algos:
  - 1
  tasks:
  - diagonal-fold
  modes:
  - simple
  demo_episodes:
  - 5
  - 20
  - 100
  sources:
  - nmpc
  seeds:
  - 0
  - 1
  - 2
  engines:
  - pybullet
- algos:
  - 1
  tasks:
  - diagonal-fold
  modes:
  - simple
  demo_episodes:
  - 20
  sources:
  - person
  seeds:
  - 0
  - 1
  - 2
  engines:
  - pybullet
- algos:
  - 1
  tasks:
  - axis-fold
  modes:
  - simple
  demo_episodes:
  - 100
  sources:
  - person
  seeds:
  - 0
  - 1
  - 2
  engines:
  - pybullet
pipeline:
- task: axis-fold
  mode: simple
  source: nmpc
  demo_episodes: 100
  algo: 1
  seed: 0
  duration_s: 1800.0
  actors: 2
  engine: pybullet
workers: null

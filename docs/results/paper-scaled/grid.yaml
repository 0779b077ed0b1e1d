protocol_key: b488373c08fa64ae
name: paper-scaled
protocol:
  pretrain_rounds: 20
  pretrain_test_every: 5
  epochs: 4
  rounds_per_epoch: 20
  test_episodes: 10
  updates_per_step: {}
  set: {}
demos:
  seed: 0
  nmpc_attempts:
    diagonal-fold: 1.5
    axis-fold: 1.5
    flatten: 2.0
blocks:
- algos:
  - 1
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
- algos:
  - 1
  - 8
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
- algos:
  - 1
  tasks:
  - diagonal-fold
  modes:
  - challenging
  demo_episodes:
  - 20
  sources:
  - nmpc
  seeds:
  - 0
  - 1
- algos:
  - 1
  tasks:
  - axis-fold
  modes:
  - challenging
  demo_episodes:
  - 100
  sources:
  - nmpc
  seeds:
  - 0
  - 1
- algos:
  - 1
  - 8
  tasks:
  - flatten
  modes:
  - simple
  demo_episodes:
  - 100
  sources:
  - nmpc
  seeds:
  - 0
  - 1
- algos:
  - 1
  tasks:
  - flatten
  modes:
  - challenging
  demo_episodes:
  - 100
  sources:
  - nmpc
  seeds:
  - 0
  - 1
pipeline:
- task: diagonal-fold
  mode: simple
  source: nmpc
  demo_episodes: 20
  algo: 1
  seed: 0
  duration_s: 900.0
  actors: 2
- task: axis-fold
  mode: simple
  source: nmpc
  demo_episodes: 100
  algo: 1
  seed: 0
  duration_s: 1200.0
  actors: 2
- task: flatten
  mode: simple
  source: nmpc
  demo_episodes: 100
  algo: 1
  seed: 0
  duration_s: 1800.0
  actors: 2
workers: null

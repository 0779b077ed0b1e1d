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
workers: null

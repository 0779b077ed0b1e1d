# The paper's experiments at the paper's scale (Section IV.A): 20 pre-training rounds tested every 5,
# 30 epochs of 20 rounds, 10 test episodes (35 test epochs), 3 seeds; each cell ends with its
# end-of-pre-training and final policy on 50 held-out starts (common/tasks/starts.py). PyBullet's
# cloth, the paper's 50 × 16 networks, the defaults of common/algo/hgcr.py. The blocks run in the order
# written, so a grid stopped part-way has the first ones finished; flattening on MuJoCo's cloth, where
# it learns, is experiments/flatten-mujoco.yaml. Run it and rebuild its report with
#   hgcr experiment run experiments/paper.yaml --out docs/results/paper
#   hgcr experiment report docs/results/paper
name: paper
protocol:
  pretrain_rounds: 20
  pretrain_test_every: 5
  epochs: 30
  rounds_per_epoch: 20
  test_episodes: 10
  heldout_episodes: 50
demos:
  seed: 0
blocks:
  # 1. HGCR-DDPG against Rainbow-DDPG on every task, both modes (the paper's headline: 2.01× reward,
  #    45 % std). 100 NMPC demonstrations for the axis fold and flattening: with 20 the 50-layer actor
  #    does not generalise to held-out demonstration states (docs/training.md)
  - {algos: [1, 8], tasks: [diagonal-fold], modes: [simple, challenging], demo_episodes: [20], sources: [nmpc],
     seeds: [0, 1, 2]}
  - {algos: [1, 8], tasks: [axis-fold], modes: [simple, challenging], demo_episodes: [100], sources: [nmpc],
     seeds: [0, 1, 2]}
  - {algos: [1, 8], tasks: [flatten], modes: [simple, challenging], demo_episodes: [100], sources: [nmpc],
     seeds: [0, 1, 2]}
  # 2. all eight algorithms on the two folds (the paper's global table)
  - {algos: [1, 2, 3, 4, 5, 6, 7, 8], tasks: [diagonal-fold], modes: [simple], demo_episodes: [20],
     sources: [nmpc], seeds: [0, 1, 2]}
  - {algos: [1, 2, 3, 4, 5, 6, 7, 8], tasks: [axis-fold], modes: [simple], demo_episodes: [100],
     sources: [nmpc], seeds: [0, 1, 2]}
  # 3. HGCR-DDPG from 5, 20 and 100 demonstrations
  - {algos: [1], tasks: [diagonal-fold], modes: [simple], demo_episodes: [5, 20, 100], sources: [nmpc],
     seeds: [0, 1, 2]}
  # 4. NMPC against the person-like demonstrator (scripted: grasps chosen by the cloth's pose, a hand's
  #    placement noise; the paper compared NMPC with human demonstrations)
  - {algos: [1], tasks: [diagonal-fold], modes: [simple], demo_episodes: [20], sources: [person], seeds: [0, 1, 2]}
  - {algos: [1], tasks: [axis-fold], modes: [simple], demo_episodes: [100], sources: [person], seeds: [0, 1, 2]}
# the distributed pipeline on the axis fold, run alone once every trainer cell has finished
pipeline:
  - {task: axis-fold, source: nmpc, demo_episodes: 100, algo: 1, seed: 0, duration_s: 1800}

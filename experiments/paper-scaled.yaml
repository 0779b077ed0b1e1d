# The paper's experiments at a scale two cores finish across sessions (hgcr experiment run resumes):
# the paper's protocol with 4 training epochs instead of 30 (9 test epochs instead of 35) and 2 seeds
# instead of 3. Run it and rebuild its report with
#   hgcr experiment run experiments/paper-scaled.yaml --out docs/results/paper-scaled
#   hgcr experiment report docs/results/paper-scaled
name: paper-scaled
protocol:
  pretrain_rounds: 20
  pretrain_test_every: 5
  epochs: 4
  rounds_per_epoch: 20
  test_episodes: 10
demos:
  seed: 0
blocks:
  # HGCR-DDPG against Rainbow-DDPG on the axis fold (100 NMPC demonstrations: with 20 the
  # 50-layer actor does not generalise to held-out demonstration states; docs/training.md)
  - {algos: [1, 8], tasks: [axis-fold], modes: [simple], demo_episodes: [100], sources: [nmpc], seeds: [0, 1]}
  # all eight algorithms on the diagonal fold
  - {algos: [1, 2, 3, 4, 5, 6, 7, 8], tasks: [diagonal-fold], modes: [simple], demo_episodes: [20],
     sources: [nmpc], seeds: [0, 1]}
  # the person-like demonstrator (grasps chosen by the cloth's pose) against NMPC
  - {algos: [1, 8], tasks: [diagonal-fold], modes: [simple], demo_episodes: [20], sources: [person], seeds: [0, 1]}
  # challenging mode (t_m halved)
  - {algos: [1], tasks: [diagonal-fold], modes: [challenging], demo_episodes: [20], sources: [nmpc], seeds: [0, 1]}
  - {algos: [1], tasks: [axis-fold], modes: [challenging], demo_episodes: [100], sources: [nmpc], seeds: [0, 1]}
  # flattening
  - {algos: [1, 8], tasks: [flatten], modes: [simple], demo_episodes: [100], sources: [nmpc], seeds: [0, 1]}
  - {algos: [1], tasks: [flatten], modes: [challenging], demo_episodes: [100], sources: [nmpc], seeds: [0, 1]}
# one cell per task also on the distributed pipeline (hgcr up, the learner preloading the dataset),
# run alone once every trainer cell has finished
pipeline:
  - {task: diagonal-fold, source: nmpc, demo_episodes: 20, algo: 1, seed: 0, duration_s: 900}
  - {task: axis-fold, source: nmpc, demo_episodes: 100, algo: 1, seed: 0, duration_s: 1200}
  - {task: flatten, source: nmpc, demo_episodes: 100, algo: 1, seed: 0, duration_s: 1800}

# HGCR-DDPG against Rainbow-DDPG on flattening MuJoCo's cloth (layers that collide; docs/sim.md),
# from the δ = 0 NMPC whose forces choose among the three outline points of largest deficit
# (docs/nmpc.md, "δ rule"), with the settings the flattening runs of docs/training.md use. Each cell
# takes about 8 minutes per epoch on one core; a stopped grid goes on where it stopped, cells too
# (hgcr train --resume). Run it and rebuild its report with
#   hgcr experiment run experiments/flatten-mujoco.yaml --out docs/results/flatten-mujoco
#   hgcr experiment report docs/results/flatten-mujoco
name: flatten-mujoco
protocol:
  pretrain_rounds: 20
  pretrain_test_every: 10
  epochs: 8
  rounds_per_epoch: 20
  test_episodes: 10
  set: {depth: 2, width: 64, lambda_bc: 10000, placement_frame: grasp}
demos:
  seed: 0
  nmpc_attempts: {flatten: 1.6}
  nmpc:
    flatten@mujoco: {delta_rule: zero, grasp: deficit, deficit_choices: 3, overshoot: 0.16, stop: false}
blocks:
  - {algos: [1, 8], tasks: [flatten], modes: [simple], engines: [mujoco], demo_episodes: [25], sources: [nmpc],
     seeds: [0, 1]}
  - {algos: [1], tasks: [flatten], modes: [challenging], engines: [mujoco], demo_episodes: [25], sources: [nmpc],
     seeds: [0, 1]}

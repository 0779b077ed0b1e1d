# Flattening on MuJoCo's cloth (layers that collide; docs/sim.md), where it learns, beside the PyBullet
# cells of experiments/paper.yaml: HGCR-DDPG against Rainbow-DDPG at the paper's scale (20 pre-training
# rounds tested every 10, 30 epochs of 20 rounds, 3 seeds, 50 held-out starts per cell), from the
# outward teacher (δ = 0 at the deficit endpoint, the placement along the octagon point's outward
# direction; docs/nmpc.md) with the networks and frame its clone needs (2 × 64, the grasp frame;
# docs/training.md, "What limits flattening"). A cell takes about 8 minutes per epoch on one core; a
# stopped grid goes on where it stopped, cells too (hgcr train --resume). Run it and rebuild its report with
#   hgcr experiment run experiments/flatten-mujoco.yaml --out docs/results/flatten-mujoco
#   hgcr experiment report docs/results/flatten-mujoco
name: flatten-mujoco
protocol:
  pretrain_rounds: 20
  pretrain_test_every: 10
  epochs: 30
  rounds_per_epoch: 20
  test_episodes: 10
  heldout_episodes: 50
  set: {depth: 2, width: 64, placement_frame: grasp}
demos:
  seed: 0
  nmpc_attempts: {flatten: 2.0}
  nmpc:
    flatten@mujoco: {grasp: deficit, delta_rule: zero, placement: outward, overshoot: 0.24, stop: false,
                     max_steps: 10}
blocks:
  - {algos: [1, 8], tasks: [flatten], modes: [simple, challenging], engines: [mujoco], demo_episodes: [63],
     sources: [nmpc], seeds: [0, 1, 2]}

# The cheapest honest world for a study on this machine, as a sweep base: robosuite lift and stack
# with real physics, the camera interface, the scripted task agent and the `mutate` optimizer with
# the less guided proposal settings of shared/notes/offline-world.md (it follows the evidence 35%
# of the time, steps twice as wide), so that some revisions are regressions. Full evaluations
# (early_stop off) so a rejected challenger's score on all B cases is known, as in the paper.
# A study over B and the selection rule (the larger of the two docs/replication.md ran):
#   hevo sweep examples/paper/robosuite-sweep.yaml --set B=5,10,20 \
#       --set selector.type=champion_challenger,unconditional --set rounds=10 \
#       --set heldout.seeds.count=10 --repeats 3 -j 2 --out runs/rs-sweep-t10
#   hevo report runs/rs-sweep-t10
# B=N keeps the first N of the 20 training cases seed-major (lift:0, stack:0, lift:1, ...).
# Relative paths resolve against this file's folder.
name: rs
seed: 0
harness:
  repo: ../../runs/robosuite-sweep-harness
  ref: main
  init_from: baseline
simulator: {type: robosuite}
interface: {type: camera}
agent: {type: scripted}
optimizer: {type: mutate, expected_direction_prob: 0.35, step_scale: 2.0}
selector: {type: champion_challenger}
executor: {type: local, workers: 2}
train:
  tasks: [lift, stack]
  seeds: {start: 0, count: 10}        # B = 20 at most
heldout:
  tasks: [lift, stack]
  seeds: {start: 1000, count: 3}      # 6 held-out cases, seeds never shown to the optimizer
rounds: 3
nodes: 1
heldout_baseline: true
early_stop: false
rollout: {time_limit_s: 120, max_turns: 80}
protected_paths: [tests]
results_dir: ../../runs/robosuite

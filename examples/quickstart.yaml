# The README's first command: a Champion-Challenger campaign on real robosuite physics with the
# scripted task agent and the mutation optimizer (no model API). A few minutes on 2 cores.
# Relative paths resolve against this file's folder.
name: quickstart
seed: 0
harness:
  repo: ../runs/quickstart/harness   # created from the shipped baseline on the first run
  ref: main
  init_from: baseline
simulator: {type: robosuite}
interface: {type: camera}
agent: {type: scripted}
optimizer: {type: mutate}
selector: {type: champion_challenger}
executor: {type: local, workers: 2}
train:
  tasks: [lift, stack]
  seeds: {start: 0, count: 10}        # B = 20 cases
heldout:
  tasks: [lift, stack]
  seeds: {start: 1000, count: 10}     # other seeds of the same tasks: never shown to the optimizer
rounds: 5
rollout: {time_limit_s: 120, max_turns: 80}
protected_paths: [tests]
results_dir: ../runs/quickstart

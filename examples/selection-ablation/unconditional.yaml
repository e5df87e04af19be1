# Selection ablation (the paper's Section 4.3): the same campaign, optimizer, agent and cases,
# differing only in the selector. Run both, then:
#   hevo report runs/ablation-champion_challenger runs/ablation-unconditional --out runs/ablation-report
name: ablation-unconditional
seed: 0
harness:
  repo: ../../runs/ablation-unconditional/harness
  ref: main
  init_from: baseline
simulator: {type: robosuite}
interface: {type: camera}
agent: {type: scripted}
optimizer: {type: mutate}
selector: {type: unconditional}
executor: {type: local, workers: 2}
train:
  tasks: [lift, stack]
  seeds: {start: 0, count: 10}        # B = 20
heldout:
  tasks: [lift, stack]
  seeds: {start: 1000, count: 10}
rounds: 10
nodes: 3
rollout: {time_limit_s: 120, max_turns: 80}
protected_paths: [tests]
results_dir: ../../runs/ablation-unconditional

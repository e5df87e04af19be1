# A sweep on hevo.testing's fakes (a point gripper lifting a block; no physics, no model API):
# it exercises the sweep, its resume and its report in minutes. Its numbers say nothing about the
# paper's questions. The fake optimizer lowers the grasp offset each round (a proposal regresses
# with probability 0.4, seeded by the campaign's seed); the fake agent's perception noise makes
# outcomes depend on the seed. Run it with the fakes registered:
#   HEVO_PLUGINS=hevo.testing.plugin hevo sweep examples/paper/fakes-sweep.yaml --set B=2,6 \
#       --set selector.type=champion_challenger,unconditional --repeats 3 --parallel 2 \
#       --out runs/fakes-sweep
#   HEVO_PLUGINS=hevo.testing.plugin hevo report runs/fakes-sweep
# Run it from the repository root (init_from names a folder relative to it); the other
# relative paths resolve against this file's folder.
name: fakes
seed: 1
harness:
  repo: ../../runs/fakes-sweep-harness
  ref: main
  init_from: testing/fake_harness   # a harness folder, relative to where hevo runs
simulator: {type: fake}
interface: {type: fake}
agent: {type: fake_agent, noise: 0.012}
optimizer: {type: fake_opt, regress_prob: 0.4}
selector: {type: champion_challenger}
executor: {type: local, workers: 2}
train:
  tasks: [lift, lift_high]
  seeds: {count: 3}                   # B = 6 at most
heldout:
  tasks: [lift]
  seeds: {start: 100, count: 6}
rounds: 3
nodes: 3
heldout_baseline: true
early_stop: false
rollout: {time_limit_s: 60}
gate: {run_tests: false}
cache: {enabled: false}
protected_paths: [tests]
results_dir: ../../runs/fakes

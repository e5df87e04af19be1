# A small campaign on a mixed robosuite + LIBERO case set: the scripted task agent, the mutation
# optimizer (no model API) and Champion-Challenger selection, two rounds. About 2-3 minutes on 2 cores.
# The libero simulator serves both kinds of task: libero/<suite>/<task> from LIBERO and, with its
# `robosuite` section, robosuite/<task> from robosuite (docs/simulators/libero.md).
# Needs `pip install 'hevo[libero]'`. Relative paths resolve against this file's folder.
name: mixed
seed: 0
harness:
  repo: ../runs/mixed/harness        # created from the shipped baseline on the first run
  ref: main
  init_from: baseline
simulator:
  type: libero
  suites: [goal, object, spatial]
  robosuite: {tasks: [lift, stack]}
  max_envs: 3
interface: {type: camera}
agent: {type: scripted}
optimizer: {type: mutate}
selector: {type: champion_challenger}
executor: {type: local, workers: 2}
train:
  tasks:
    - robosuite/lift
    - libero/goal/put_the_bowl_on_the_plate
    - libero/object/pick_up_the_alphabet_soup_and_place_it_in_the_basket
  seeds: {start: 0, count: 2}        # B = 6 cases
heldout:
  tasks:
    - robosuite/stack
    - libero/spatial/pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate
  seeds: {start: 0, count: 1}
rounds: 2
rollout: {time_limit_s: 300, max_turns: 80}
protected_paths: [tests]
results_dir: ../runs/mixed

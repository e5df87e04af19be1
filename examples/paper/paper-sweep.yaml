# The paper's study as one sweep: B in {5, 10, 20, 100} x {champion_challenger, unconditional}
# (+ paired_test, sequential), T = 30, with the robosuite + LIBERO training tasks and the disjoint
# LIBERO held-out tasks of examples/paper/train-b100.yaml (see there for the task choice). Five
# held-out nodes per campaign, the baseline evaluated on the held-out set, and full evaluations
# (early_stop off) so every rejected challenger's score on all B cases is known.
#   hevo sweep examples/paper/paper-sweep.yaml --set B=5,10,20,100 \
#       --set selector.type=champion_challenger,unconditional,paired_test,sequential \
#       --repeats 3 --parallel 4 --executor ray --ray-cpus 400 --out runs/paper-sweep
#   hevo report runs/paper-sweep
# B=N keeps the first N of the 100 training cases seed-major: B=10 is seed 0 of every task,
# B=20 seeds 0-1, B=100 seeds 0-9 (the paper's B=5 spec picks five particular tasks instead;
# here it is seed 0 of the first five listed). The scripted agent and mutate optimizer run it
# without a model API; for the paper's agents swap those sections (--set 'agent={type: codex,
# ...}' --set 'optimizer={type: codex, ...}'). At the paper's scale this is 4 x 4 x 3 = 48
# campaigns and about 79,000 rollouts: a cluster's job, not a laptop's (docs/replication.md).
# Needs `pip install 'hevo[libero]'`. Relative paths resolve against this file's folder.
name: paper
seed: 0
harness:
  repo: ../../runs/paper-sweep-harness
  ref: main
  init_from: baseline
simulator:
  type: libero
  robosuite: {tasks: [lift, square, stack]}
interface: {type: camera}
agent: {type: scripted}
optimizer: {type: mutate}
selector: {type: champion_challenger}
executor: {type: local, workers: 2}
train:
  tasks:
    - robosuite/lift
    - robosuite/square
    - robosuite/stack
    - libero/object/pick_up_the_alphabet_soup_and_place_it_in_the_basket
    - libero/object/pick_up_the_ketchup_and_place_it_in_the_basket
    - libero/goal/put_the_bowl_on_the_plate
    - libero/goal/put_the_wine_bottle_on_top_of_the_cabinet
    - libero/spatial/pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate
    - libero/90/KITCHEN_SCENE1_put_the_black_bowl_on_the_plate
    - libero/10/LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket
  seeds: {start: 0, count: 10}         # B = 100 at most
heldout:
  tasks:
    - libero/object/pick_up_the_cream_cheese_and_place_it_in_the_basket
    - libero/object/pick_up_the_tomato_sauce_and_place_it_in_the_basket
    - libero/object/pick_up_the_milk_and_place_it_in_the_basket
    - libero/spatial/pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate
    - libero/spatial/pick_up_the_black_bowl_on_the_cookie_box_and_place_it_on_the_plate
    - libero/goal/put_the_bowl_on_the_stove
    - libero/goal/put_the_cream_cheese_in_the_bowl
    - libero/90/KITCHEN_SCENE7_put_the_white_bowl_on_the_plate
    - libero/90/LIVING_ROOM_SCENE5_put_the_red_mug_on_the_left_plate
    - libero/90/STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_front_compartment_of_the_caddy
  seeds: {start: 0, count: 10}
rounds: 30
nodes: 5
heldout_baseline: true
early_stop: false
rollout: {time_limit_s: 1800, max_turns: 200}
protected_paths: [tests]
results_dir: ../../runs/paper

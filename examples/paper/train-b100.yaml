# The paper's setup (Setup section): the training sample is drawn from ten tabletop tasks, robosuite's
# lift, square and stack and seven LIBERO tasks across the Object, Goal, Spatial, 90 and 10 suites;
# the held-out set is ten other LIBERO tasks from Object, Spatial, Goal and 90, ten seeds each
# (100 rollouts). The paper does not name its LIBERO tasks: these are hevo's choice, mostly
# pick-and-place, listed with their LIBERO suite and index (docs/simulators/libero.md). Seeds 0-9 of
# a LIBERO task are its first ten fixed initial states; robosuite seeds draw the placement.
# This campaign: B = 100, ten seeds (0-9) of each training task.
# The paper's task agent was Codex through MCP with a 30-minute limit per rollout, looking at a
# browser 3D GUI: the viser interface here (one Chromium per host, a page per rollout; needs
# Debian's chromium). This spec runs the scripted agent and the mutation optimizer so it works
# without a model API. Swap the agent and optimizer sections to run the real thing. Relative
# paths resolve against this file's folder.
# Needs `pip install 'hevo[libero,viser]'`.
name: paper-b100
seed: 0
harness:
  repo: ../../runs/paper-b100/harness
  ref: main
  init_from: baseline
simulator:
  type: libero                       # serves LIBERO's tasks and, through `robosuite`, robosuite's
  robosuite: {tasks: [lift, square, stack]}
interface: {type: viser}           # the paper's browser GUI: point cloud, virtual target gripper
agent: {type: scripted}
optimizer: {type: mutate}
selector: {type: champion_challenger}
executor: {type: local, workers: 2}
train:
  tasks:
    - robosuite/lift  # robosuite
    - robosuite/square  # robosuite
    - robosuite/stack  # robosuite
    - libero/object/pick_up_the_alphabet_soup_and_place_it_in_the_basket  # LIBERO-Object 0
    - libero/object/pick_up_the_ketchup_and_place_it_in_the_basket  # LIBERO-Object 4
    - libero/goal/put_the_bowl_on_the_plate  # LIBERO-Goal 8
    - libero/goal/put_the_wine_bottle_on_top_of_the_cabinet  # LIBERO-Goal 2
    - libero/spatial/pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate  # LIBERO-Spatial 1
    - libero/90/KITCHEN_SCENE1_put_the_black_bowl_on_the_plate  # LIBERO-90 9
    - libero/10/LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket  # LIBERO-10 0
  seeds: {start: 0, count: 10}         # B = 100
heldout:
  tasks:
    - libero/object/pick_up_the_cream_cheese_and_place_it_in_the_basket  # LIBERO-Object 1
    - libero/object/pick_up_the_tomato_sauce_and_place_it_in_the_basket  # LIBERO-Object 5
    - libero/object/pick_up_the_milk_and_place_it_in_the_basket  # LIBERO-Object 7
    - libero/spatial/pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate  # LIBERO-Spatial 2
    - libero/spatial/pick_up_the_black_bowl_on_the_cookie_box_and_place_it_on_the_plate  # LIBERO-Spatial 3
    - libero/goal/put_the_bowl_on_the_stove  # LIBERO-Goal 1
    - libero/goal/put_the_cream_cheese_in_the_bowl  # LIBERO-Goal 6
    - libero/90/KITCHEN_SCENE7_put_the_white_bowl_on_the_plate  # LIBERO-90 36
    - libero/90/LIVING_ROOM_SCENE5_put_the_red_mug_on_the_left_plate  # LIBERO-90 65
    - libero/90/STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_front_compartment_of_the_caddy  # LIBERO-90 73
  seeds: {start: 0, count: 10}       # 100 held-out rollouts, tasks disjoint from training
rounds: 30
nodes: 5
rollout: {time_limit_s: 1800, max_turns: 200}
protected_paths: [tests]
results_dir: ../../runs/paper-b100

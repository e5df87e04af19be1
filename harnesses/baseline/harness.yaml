# The baseline harness: hand-written, plausible, not tuned. hevo evolves it.
# Every number in `guide` and every tool limit that prompt.md mentions is repeated there on a line
# tagged [guide.<key>] or [params.<key>]; tests/test_harness_tools.py checks they agree.
schema_version: 1
name: baseline
description: >-
  Pose a virtual target gripper, execute it as a waypoint, pick and place with a parallel
  gripper. Tools: screenshot, list_objects, locate, get_state, move_target, set_target,
  rotate_target, gripper, execute, end_episode.
prompt: prompt.md
tools: tools.py
tests: tests
limits:
  max_turns: 60                     # tool calls before the episode ends
params:                             # read by tools.py (see Params there)
  max_translation_m: 0.05           # the target moves at most this far per move/set call
  max_rotation_deg: 30.0            # rotate_target turns at most this far per call
  max_segment_m: 0.3                # execute refuses a target farther than this from the arm
  max_executes: 30                  # executions per episode
  execute_max_steps: 150            # controller steps per execute
  execute_tolerance_m: 0.01         # an execute stops this close to the target
  gripper_settle_steps: 6           # steps the gripper gets to act in place
  screenshot_after_execute: false   # attach a picture to every execute result
  screenshot_width: 256
  screenshot_height: 256
  locate_center: mean               # mean of the visible points, or bbox (middle of the extent)
  locate_min_points: 10             # fewer points: the object is not visible
  locate_trim_pct: 0.0              # percent of points ignored at each end of the extent
guide:                              # the operating guide in machine-readable form
  version: 1
  procedure:
    pick: [open, approach, descend, close, lift]
    place: [carry, lower, release, retreat]
  observe:
    screenshot_at_start: true       # look at the scene before acting
  perception:
    locate_repeats: 1               # locate calls averaged for one estimate
    relocate_near: false            # locate again from the approach pose before descending
  motion:
    segment_m: 0.25                 # longest waypoint staged for one execute
    check_target: false             # compare the staged target with the plan before executing
  pick:
    approach_height_m: 0.05         # gap above the object's top at the approach waypoint
    grasp_offset_z_m: 0.0           # grasp height relative to the located centre
    lift_height_m: 0.05             # rise after closing the gripper
    verify_grasp: false             # check `holding` after the lift and retry when empty
    max_attempts: 2                 # grasp attempts when verify_grasp is on
  place:
    carry_clearance_m: 0.04         # gap under the held object while carrying
    release_height_m: 0.03          # gap under the held object when it is released
    retreat_height_m: 0.05          # rise after releasing
    align_yaw: false                # turn the held object to the support's heading first
  finish:
    verify_before_end: false        # locate the objects again and redo a failed step first

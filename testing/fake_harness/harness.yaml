schema_version: 1
name: fake
description: "The fakes harness of hevo.testing with locate, move_to, grip and end."
prompt: prompt.md
tools: tools.py
tests: tests
limits:
  max_turns: 20
params:
  max_move_m: 0.5
guide:
  grasp_offset: 0.02
  lift: 0.1

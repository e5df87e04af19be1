# Claude Code as the task agent and as the optimizer agent on robosuite's Lift, Stack and Square
# with the viser interface (the paper's browser 3D GUI) and the shipped baseline harness.
#
#   pip install 'hevo[robosuite,mcp,viser]'; apt-get install -y chromium
#   npm install -g @anthropic-ai/claude-code@2.1.346
#   export ANTHROPIC_API_KEY=sk-ant-...
#   hevo run examples/agents/claude.yaml
#
# Cost (docs/agents-llm.md has the arithmetic): about $1.5 a 60-turn rollout with Opus 5.5 at the
# prices Claude Code 2.1.346 itself charges ($4 in, $0.20 cached, $20 out per million tokens):
# about $22 of rollouts a round here (B = 15) plus about $3 a proposal, and about $150 a round at
# the paper's B = 100. Claude Code reports its own cost per run (use_cli_cost), which the budget counts.
# Relative paths resolve against this file's folder.
name: claude-robosuite
seed: 0
harness:
  repo: ../../runs/claude-robosuite/harness
  ref: main
  init_from: baseline
simulator: {type: robosuite}
interface: {type: viser}            # the paper's browser GUI (docs/interfaces/viser.md)
agent:
  type: claude
  model: claude-opus-5-5
  effort: high
  api_key_env: ANTHROPIC_API_KEY
optimizer:
  type: claude
  model: claude-opus-5-5
  effort: high
  api_key_env: ANTHROPIC_API_KEY
  session: campaign
  time_limit_s: 3600
selector: {type: champion_challenger}
executor: {type: local, workers: 4}
train:
  tasks: [lift, stack, square]
  seeds: {start: 0, count: 5}         # B = 15
heldout:
  tasks: [lift, stack, square]
  seeds: {start: 1000, count: 5}
rounds: 10
rollout: {time_limit_s: 1800, max_turns: 200}
gate: {repair_tries: 2}
protected_paths: [tests]
results_dir: ../../runs/claude-robosuite
budget_usd: 400
prices:                               # what Claude Code 2.1.346 charges for this model
  claude-opus-5-5: {input_per_mtok: 4.0, cached_input_per_mtok: 0.2, output_per_mtok: 20.0}

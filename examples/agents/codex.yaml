# Codex as the task agent and as the optimizer agent, as in the paper (GPT-5.6 Sol, the highest
# reasoning effort, MCP tools, 30 minutes a rollout, Champion-Challenger selection), on robosuite's
# Lift, Stack and Square with the viser interface (the paper's browser 3D GUI) and the shipped
# baseline harness.
#
#   pip install 'hevo[robosuite,mcp,viser]'; apt-get install -y chromium
#   npm install -g @openai/codex@0.172.0
#   export OPENAI_API_KEY=sk-...
#   hevo run examples/agents/codex.yaml
#
# Cost (docs/agents-llm.md has the arithmetic): about $2.9 a 60-turn rollout at GPT-5.6 Sol's list
# prices: about $44 of rollouts a round here (B = 15) plus about $5 a proposal, and about $300 a
# round at the paper's B = 100. budget_usd stops the campaign cleanly between rollouts; run
# again with a larger budget to resume. Relative paths resolve against this file's folder.
name: codex-robosuite
seed: 0
harness:
  repo: ../../runs/codex-robosuite/harness   # created from the shipped baseline on the first run
  ref: main
  init_from: baseline
simulator: {type: robosuite}
interface: {type: viser}            # the paper's browser GUI (docs/interfaces/viser.md)
agent:
  type: codex
  model: gpt-5.6-sol
  reasoning_effort: max
  api_key_env: OPENAI_API_KEY
optimizer:
  type: codex
  model: gpt-5.6-sol
  reasoning_effort: max
  api_key_env: OPENAI_API_KEY
  session: campaign          # one persistent optimizer session, as in the paper
  time_limit_s: 3600
selector: {type: champion_challenger}
executor: {type: local, workers: 4}
train:
  tasks: [lift, stack, square]
  seeds: {start: 0, count: 5}         # B = 15
heldout:
  tasks: [lift, stack, square]
  seeds: {start: 1000, count: 5}      # other seeds: never shown to the optimizer
rounds: 10
rollout: {time_limit_s: 1800, max_turns: 200}
gate: {repair_tries: 2}
protected_paths: [tests]
results_dir: ../../runs/codex-robosuite
budget_usd: 600
prices:                               # USD per million tokens (list prices, June 2026)
  gpt-5.6-sol: {input_per_mtok: 5.0, cached_input_per_mtok: 0.5, output_per_mtok: 30.0}

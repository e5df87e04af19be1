# Any OpenAI-compatible chat-completions model as the task agent (here GPT-5.6 Terra on OpenAI's
# API; see the comments to use vLLM, Ollama, LM Studio or a gateway), Codex as the optimizer, on
# robosuite's Lift, Stack and Square with the viser interface (the paper's browser 3D GUI) and the
# shipped baseline harness.
#
#   pip install 'hevo[robosuite,mcp,viser,openai]'; apt-get install -y chromium
#   npm install -g @openai/codex@0.172.0          # for the optimizer
#   export OPENAI_API_KEY=sk-...
#   hevo run examples/agents/openai.yaml
#
# Cost (docs/agents-llm.md): about $1.0 a 60-turn rollout with GPT-5.6 Terra ($2.50 in, $0.25
# cached, $15 out per million tokens; it keeps only the newest 4 screenshots in context): about
# $15 of rollouts a round here (B = 15) plus about $5 a Codex proposal, and about $110 a round at
# B = 100. A local
# model costs nothing but your GPU. Relative paths resolve against this file's folder.
name: openai-robosuite
seed: 0
harness:
  repo: ../../runs/openai-robosuite/harness
  ref: main
  init_from: baseline
simulator: {type: robosuite}
interface: {type: viser}            # the paper's browser GUI (docs/interfaces/viser.md)
agent:
  type: openai
  model: gpt-5.6-terra
  base_url: https://api.openai.com/v1     # vLLM: http://localhost:8000/v1, Ollama: http://localhost:11434/v1
  api_key_env: OPENAI_API_KEY             # null for a local server that needs no key
  reasoning_effort: high                  # drop for models without reasoning_effort
  keep_images: 4
  max_retries: 6
optimizer:
  type: codex
  model: gpt-5.6-sol
  reasoning_effort: high
  api_key_env: OPENAI_API_KEY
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
protected_paths: [tests]
results_dir: ../../runs/openai-robosuite
budget_usd: 300
prices:
  gpt-5.6-terra: {input_per_mtok: 2.5, cached_input_per_mtok: 0.25, output_per_mtok: 15.0}
  gpt-5.6-sol: {input_per_mtok: 5.0, cached_input_per_mtok: 0.5, output_per_mtok: 30.0}

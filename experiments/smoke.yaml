# The paper experiment shrunk to run in seconds: for tests and CI. Same problem, tiny buffer and budgets.
name: smoke
seed: 0
mode: model_free
data:
  transitions: 2000
  episode_steps: 10
  parallel: 200
  threads: 1
eval_steps: 60

# The paper experiment shrunk to run in seconds: for tests and CI. Same problem, tiny buffer and budgets.
name: smoke
data:
  transitions: 2000
  episode_steps: 10
  parallel: 200
  threads: 1              # one collection thread: the tests run beside each other on small CI machines
eval_steps: 60
eval_gap_states: 0        # the gap over states (NLP references, the kernel) is tested on its own
dynamics: {steps: 200}
pev: {max_iters: 3, steps_per_iter: 20, minibatch: 256}
constraint: {steps: 40, warmup_steps: 100}
pim: {disturbance_steps: 5}
training: {pi_iterations: 3, min_pi_iterations: 1, batch: 512, initial_fit_steps: 200, select: state_cost, select_states: 16}  # select: the selection's path in every test run

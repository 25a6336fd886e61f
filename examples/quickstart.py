"""The README's ten lines: derive a spec, merge five recurrent policies three ways.

Runs in about 10 s on one core (fleetmerge's merges use one torch thread unless told otherwise:
``fleetmerge.threads.set_threads``)."""

import torch

from fleetmerge.merge import fedavg, fleet_merge, git_rebasin
from fleetmerge.policies import PolicyConfig, RecurrentCore

policies = [RecurrentCore(PolicyConfig(obs_dim=8, action_dim=2, hidden=64, layers=2)) for _ in range(5)]
spec = policies[0].permutation_spec()  # derived from the model and checked numerically
models = [p.state_dict() for p in policies]  # in practice: each robot's trained weights
merged = fleet_merge(spec, models).params  # N models at once, each aligned to the others
baseline = fedavg(spec, models).params  # the same signature for every merger
rebasin = git_rebasin(spec, models)  # .params, .perms (one per model), .info
policies[0].load_state_dict(merged)
actions = policies[0](torch.zeros(1, 4, 8))[0]  # the merged policy runs like any other
print(f"5 policies merged three ways; the FLEET-MERGE policy's actions for 4 steps: {tuple(actions.shape)}")
print(f"Git Re-Basin's weight matching converged in {rebasin.info['sweeps']} sweeps")

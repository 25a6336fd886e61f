"""The README's ten lines: derive a spec, merge five recurrent policies three ways."""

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
print(policies[0](torch.zeros(1, 4, 8))[0].shape, rebasin.info["sweeps"], "sweeps")

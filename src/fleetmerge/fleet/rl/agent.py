"""The merged RL module: a recurrent actor and (for PPO) a recurrent critic, each a ``RecurrentCore``.

Both cores are merged; their permutation specs are combined under the ``actor.`` / ``critic.``
prefixes, so the actor's and critic's hidden units get independent permutations. The hidden state is
explicit: ``forward(obs, state) -> (out, values, state)`` with ``state = (actor, critic)``; ``out``
holds the parameters of the action distribution (``agent.head``, :mod:`fleetmerge.fleet.rl.actions`):
categorical logits, or a Gaussian's mean and state-independent log-std (``actor.log_std``, merged
like any other weight and never permuted: action dimensions have no symmetry).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import nn
from torch.nn.utils.rnn import pack_padded_sequence, pad_sequence

from fleetmerge.fleet.rl.actions import ActionHead, Categorical, Gaussian
from fleetmerge.policies import PolicyConfig, RecurrentCore, State
from fleetmerge.policies.core import plain_cpu_rnn
from fleetmerge.symmetry import AxisPerm, PermutationSpec

AgentState = tuple[State, State | None]
"""``(actor state, critic state or None)``; each ``(layers, B, H)`` (GRU) or a pair of them (LSTM)."""


@dataclass(frozen=True)
class AgentConfig:
    """Architecture of the recurrent actor-critic."""

    obs_dim: int = 2
    """Observation size."""
    num_actions: int = 2
    """Discrete actions (the actor outputs their logits), or with ``gaussian`` the action dimensions."""
    gaussian: bool = False
    """Continuous actions in [-1, 1]: a Gaussian head (mean from the core, state-independent log-std)."""
    core: Literal["lstm", "gru"] = "gru"
    """Recurrent core of both networks."""
    hidden: int = 32
    """Recurrent units of each network."""
    encoder: tuple[int, ...] = (32,)
    """MLP encoder before the recurrent layer."""
    critic: bool = True
    """Build the recurrent critic (PPO); REINFORCE needs none."""
    obs_scale: tuple[float, ...] = (2.4, 0.21)
    """Fixed observation scale (CartPole's termination thresholds): the cores read ``obs / obs_scale``.
    A constant shared by the whole fleet, so there are no normalisation statistics to merge."""

    def __post_init__(self) -> None:
        if len(self.obs_scale) != self.obs_dim:
            raise ValueError(f"obs_scale has {len(self.obs_scale)} entries for obs_dim {self.obs_dim}")

    @property
    def head(self) -> ActionHead:
        return Gaussian(self.num_actions) if self.gaussian else Categorical(self.num_actions)

    def policy_config(self, outputs: int, gaussian: bool = False) -> PolicyConfig:
        return PolicyConfig(
            obs_dim=self.obs_dim,
            action_dim=outputs,
            encoder=self.encoder,
            core=self.core,
            hidden=self.hidden,
            activation="tanh",
            gaussian=gaussian,
        )


def map_state(fn: Callable[[torch.Tensor], torch.Tensor], state: AgentState) -> AgentState:
    """Apply ``fn`` to every tensor of an agent state."""

    def one(s: State | None) -> State | None:
        if s is None:
            return None
        return (fn(s[0]), fn(s[1])) if isinstance(s, tuple) else fn(s)

    actor = one(state[0])
    assert actor is not None
    return actor, one(state[1])


def reset_done(state: AgentState, done: torch.Tensor) -> AgentState:
    """Zero the hidden state of the batch rows where ``done`` ``(B,)`` is true (a new episode)."""
    keep = (~done).to(torch.float32)[None, :, None]
    return map_state(lambda t: t * keep, state)


def select_rows(state: AgentState, rows: torch.Tensor) -> AgentState:
    """The batch rows ``rows`` of a state (axis 1 of every tensor)."""
    return map_state(lambda t: t.index_select(1, rows), state)


def prefixed_spec(specs: dict[str, PermutationSpec]) -> PermutationSpec:
    """One spec over ``{prefix}.{key}`` from one spec per sub-module; permutation names are prefixed too."""
    sizes = {f"{p}.{n}": size for p, spec in specs.items() for n, size in spec.sizes.items()}
    axes = {
        f"{p}.{key}": tuple(None if e is None else AxisPerm(f"{p}.{e.name}", e.blocks) for e in entries)
        for p, spec in specs.items()
        for key, entries in spec.axes.items()
    }
    return PermutationSpec(sizes, axes)


class RecurrentActorCritic(nn.Module):
    """``forward(obs (B, L, obs_dim), state) -> (out (B, L, W), values (B, L) or None, state)``;
    ``out`` parametrises ``self.head`` (``W`` = actions, or 2 × action dims for the Gaussian)."""

    def __init__(self, config: AgentConfig) -> None:
        super().__init__()
        self.config = config
        self.head = config.head
        self.actor = RecurrentCore(config.policy_config(self.head.core_outputs, config.gaussian))
        self.critic = RecurrentCore(config.policy_config(1)) if config.critic else None
        self.obs_scale = torch.tensor(config.obs_scale, dtype=torch.float32)

    def cores(self) -> list[RecurrentCore | None]:
        return [self.actor, self.critic]

    def initial_state(self, batch_size: int) -> AgentState:
        critic = None if self.critic is None else self.critic.initial_state(batch_size)
        return self.actor.initial_state(batch_size), critic

    def forward(
        self, obs: torch.Tensor, state: AgentState | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | None, AgentState]:
        actor_state, critic_state = state if state is not None else (None, None)
        logits, actor_next = self.actor_out(obs, actor_state)
        if self.critic is None:
            return logits, None, (actor_next, None)
        values, critic_next = self.critic(obs / self.obs_scale, critic_state)
        return logits, values[..., 0], (actor_next, critic_next)

    def actor_out(self, obs: torch.Tensor, state: State | None = None) -> tuple[torch.Tensor, State]:
        """The actor alone (acting without the critic): ``(out (B, L, W), actor state)``."""
        out, actor_next = self.actor(obs / self.obs_scale, state)
        if self.config.gaussian:
            out = torch.cat([out, self.actor.log_std.expand_as(out)], dim=-1)
        return out, actor_next

    @torch.no_grad()
    def burn_in(self, histories: Sequence[np.ndarray]) -> AgentState:
        """The hidden state after reading each env's episode so far, ``histories[e]`` ``(L_e, obs_dim)``.

        Recomputed with the current weights (so a state is never stale after an update or a merge);
        an empty history gives the initial (zero) state.
        """
        return _final_state(self.actor, histories, self.obs_scale), (
            None if self.critic is None else _final_state(self.critic, histories, self.obs_scale)
        )

    def permutation_spec(self) -> PermutationSpec:
        """The combined spec of the actor and critic (each derived and checked numerically)."""
        specs = {"actor": self.actor.permutation_spec()}
        if self.critic is not None:
            specs["critic"] = self.critic.permutation_spec()
        return prefixed_spec(specs)


def _final_state(core: RecurrentCore, histories: Sequence[np.ndarray], scale: torch.Tensor) -> State:
    state = core.initial_state(len(histories))
    rows = [i for i, h in enumerate(histories) if len(h)]
    if not rows:
        return state
    seqs = [torch.as_tensor(np.asarray(histories[i], dtype=np.float32)) / scale for i in rows]
    lengths = torch.tensor([len(s) for s in seqs])
    features = core.encoder(pad_sequence(seqs, batch_first=True))
    packed = pack_padded_sequence(features, lengths, batch_first=True, enforce_sorted=False)
    with plain_cpu_rnn():  # not mkldnn.flags: it also sets allow_tf32, which warns on every call
        _, final = core.rnn(packed)
    index = torch.tensor(rows)
    if isinstance(state, tuple) and isinstance(final, tuple):
        h, c = state
        h[:, index], c[:, index] = final[0], final[1]
        return h, c
    assert isinstance(state, torch.Tensor) and isinstance(final, torch.Tensor)
    state[:, index] = final
    return state

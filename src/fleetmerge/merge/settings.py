"""FLEET-MERGE's alignment settings (:class:`AlignConfig`), importable without torch (the command
line reads them to build its options)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

AGGREGATION_RULES = ("mean", "median", "trimmed", "clip")
"""How a merge combines its aligned models (``fleetmerge.merge.robust``): the sample-weighted mean,
the coordinate-wise median, the trimmed mean, or the mean of updates clipped to the median norm."""


@dataclass(frozen=True)
class AlignConfig:
    """Settings of one soft alignment (defaults of Peña et al. 2023 where they have one)."""

    steps: int = 100
    """AdamW steps on the Sinkhorn logits."""
    lr: float = 0.1
    """AdamW learning rate on the logits."""
    weight_decay: float = 0.0
    """AdamW weight decay on the logits."""
    tau: float = 1.0
    """Sinkhorn temperature."""
    sinkhorn_iters: int = 20
    """Row/column normalisation pairs per Sinkhorn call at most."""
    sinkhorn_tol: float = 1e-5
    """Each Sinkhorn call starts from the previous step's potentials and stops once the row potential
    moves by less than this (0: always ``sinkhorn_iters`` pairs from scratch)."""
    matmul: Literal["auto", "float32", "bfloat16"] = "auto"
    """Dtype of the soft-permutation products. ``auto``: bfloat16 on a CPU where it is at least twice
    as fast as float32 (matrix units, e.g. AMX) and the permutation has at least 128 units, else
    float32. The hard projection, the guard and every result stay float32."""
    init_diag: float = 0.1
    """Start ``(1 - β)·uniform + β·identity`` with this β: a soft identity (0.1 beat 0.5 and 0.02 in
    ``perf/align_calibration.py``; a sharp start barely moves in 100 AdamW steps)."""
    init: Literal["identity", "weight_matching"] = "weight_matching"
    """Where a model's first alignment starts: at the weight-matching permutation onto its target
    (``(1 - β)·uniform + β·P`` with ``P`` from :func:`weight_matching`, exact and cheap; the default,
    because from the identity 100 soft steps miss permutations that exist: docs/merging.md,
    "Exact alignments"), which the objective then refines, or at the identity (the paper's).
    Warm starts (``logits``) win."""
    skip_matched: bool = True
    """With ``init="weight_matching"``: when weight matching finds the identity (a model trained from
    the anchor, whose units still correspond to it), keep the identity without the soft alignment.
    The guard keeps a permutation only if it brings the weights closer to the anchor than the
    identity, and exact matching found none; in every measured round the full path kept the identity
    too (docs/merging.md, "When nothing can be aligned"). False runs the soft alignment anyway."""
    interpolate: bool = True
    """Data objective: evaluate ``loss_i`` at ``(1-λ)·anchor + λ·S(θ_i)``, λ~U(0,1); else at ``S(θ_i)``."""
    hard: bool = True
    """Project the soft permutation to a hard one before averaging (False only for the ablation)."""
    guard: bool = True
    """Keep the best of the identity, the start permutation and the hard projection: a permutation
    other than the identity only if it brings ``θ`` closer to the anchor in weight space, and of
    those the lowest on the objective at the point ``(1 - g)·anchor + g·P·θ`` (``g = guard_at``;
    data-free: the closest). The soft optimum, once projected, can be worse than not permuting or
    than where it started; a permutation that helps the robot's own loss but moves its weights away
    from the anchor mixes units that the other robots did not swap — docs/merging.md."""
    guard_at: float = 0.5
    """The guard's interpolation weight ``g`` (0.5: the midpoint of the path)."""
    match_margin: float = 0.0
    """The probe mergers (activation matching, RegMean): a layer's units keep their order unless
    matching them raises its mean activation correlation with the reference's by at least this
    (0: always the best matching). Against an untrained broadcast, matching moves units that do
    correspond (docs/algorithms/regmean.md)."""

    def __post_init__(self) -> None:
        if self.steps < 0 or self.sinkhorn_iters < 1:
            raise ValueError("steps must be >= 0 and sinkhorn_iters >= 1")
        if not 0.0 < self.init_diag < 1.0:
            raise ValueError(f"init_diag must lie in (0, 1), got {self.init_diag}")
        if self.tau <= 0 or self.lr <= 0:
            raise ValueError("tau and lr must be positive")
        if self.matmul not in ("auto", "float32", "bfloat16"):
            raise ValueError(f"matmul must be auto, float32 or bfloat16, got {self.matmul!r}")
        if self.sinkhorn_tol < 0:
            raise ValueError(f"sinkhorn_tol must be >= 0, got {self.sinkhorn_tol}")
        if not 0.0 < self.guard_at <= 1.0:
            raise ValueError(f"guard_at must lie in (0, 1], got {self.guard_at}")
        if not 0.0 <= self.match_margin <= 2.0:
            raise ValueError(
                f"match_margin is a gain in mean correlation, in [0, 2], got {self.match_margin}"
            )
        if self.init not in ("identity", "weight_matching"):
            raise ValueError(f"init must be identity or weight_matching, got {self.init!r}")

"""Test-wide settings."""

import os

import torch
from hypothesis import settings

# CI draws the same examples on every run (a failure there reproduces); local runs explore new ones.
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")

# One intra-op thread: the tests' models are tiny, and on a 2-core machine two OpenMP threads made a
# small LSTM step ~90x slower whenever the other core was busy (549 ms against 6 ms, measured).
torch.set_num_threads(1)

"""Test-wide settings."""

import torch

# One intra-op thread: the tests' models are tiny, and on a 2-core machine two OpenMP threads made a
# small LSTM step ~90x slower whenever the other core was busy (549 ms against 6 ms, measured).
torch.set_num_threads(1)

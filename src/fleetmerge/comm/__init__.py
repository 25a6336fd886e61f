"""What a fleet sends: compressed updates and broadcasts with error feedback (docs/compression.md).

- :class:`Compression` (``comm.settings``, importable without torch): the codec a run uses;
- ``comm.codec``: :func:`~fleetmerge.comm.codec.encode` / :func:`~fleetmerge.comm.codec.decode`, a
  delta as the tensors that travel, and back;
- ``comm.channel``: :class:`~fleetmerge.comm.channel.Channel`, both directions of a run's rounds,
  with the robots' residuals, the broadcast the robots hold, and the bytes each message took.

Only the settings are imported here, so that the command line reads them without torch.
"""

from fleetmerge.comm.settings import CODECS, Compression

__all__ = ["CODECS", "Compression"]

"""The fleet on Flower (optional extra ``flower``): the same robot and server steps over the Message API.

- :mod:`~fleetmerge.flower.settings`: what a Flower run needs, as Flower user config;
- :mod:`~fleetmerge.flower.codec`: weights, round configs and updates <-> Flower records;
- :mod:`~fleetmerge.flower.strategy`: :class:`FleetMergeStrategy`, a ``FedAvg`` subclass whose
  ``aggregate_train`` is :func:`fleetmerge.fleet.server.merge_updates`;
- :mod:`~fleetmerge.flower.client_app`: the ``ClientApp`` (train = :func:`robot_step`);
- :mod:`~fleetmerge.flower.server_app`: the ``ServerApp`` (checkpoints every round, resumes);
- :mod:`~fleetmerge.flower.simulation`: ``fleetmerge flower simulate``;
- :mod:`~fleetmerge.flower.deploy`: TLS certificates, node keys, the app directory, run submission.

Nothing here is imported by ``fleetmerge`` itself: ``flwr`` is only needed when these modules are.
"""

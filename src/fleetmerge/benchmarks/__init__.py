"""Fleet benchmarks: what each robot holds, the policy it trains, how the fleet is scored."""

from fleetmerge.fleet.benchmark import Benchmark, FleetData, RobotDataset, bc_loss

__all__ = ["Benchmark", "FleetData", "RobotDataset", "bc_loss"]

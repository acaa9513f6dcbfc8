"""TorchRL LossModules of dgacrl: thin wrappers over the models' ``loss`` methods (math stays in the models).

Each returns a TensorDict whose ``loss_*`` entries sum to the objective (TorchRL convention: a trainer sums
them); other entries (``mse_*``, ``awr_weight_mean``) are detached values for logging.
"""

from dgacrl.objectives.dynamics import DynamicsLoss
from dgacrl.objectives.flow_bc import FlowBCLoss
from dgacrl.objectives.policy_extraction import AWRLoss, CFGRLLoss
from dgacrl.objectives.value import ValueLoss

__all__ = ["AWRLoss", "CFGRLLoss", "DynamicsLoss", "FlowBCLoss", "ValueLoss"]

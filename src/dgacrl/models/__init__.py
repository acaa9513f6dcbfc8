"""Neural models of dgacrl: flow policy pi_theta, CDiT dynamics f_phi, value V_psi (docs/models.md).

Pure flow-matching math lives in ``flow``; shared blocks in ``layers``; configs in ``config``.
"""

from dgacrl.models.config import (
    DataShapes,
    DynamicsConfig,
    ModelsConfig,
    PolicyConfig,
    ValueConfig,
    load_model_config,
)
from dgacrl.models.dynamics import CDiTDynamics
from dgacrl.models.factory import fit_normalizers, make_models, parameter_counts
from dgacrl.models.language import InstructionVocab, LanguageEmbedding, SentenceEncoder
from dgacrl.models.layers import Normalizer, count_parameters
from dgacrl.models.policy import NULL_INDICATOR, FlowPolicy
from dgacrl.models.value import ValueModel

__all__ = [
    "CDiTDynamics",
    "DataShapes",
    "DynamicsConfig",
    "FlowPolicy",
    "InstructionVocab",
    "LanguageEmbedding",
    "ModelsConfig",
    "NULL_INDICATOR",
    "Normalizer",
    "PolicyConfig",
    "SentenceEncoder",
    "ValueConfig",
    "ValueModel",
    "count_parameters",
    "fit_normalizers",
    "load_model_config",
    "make_models",
    "parameter_counts",
]

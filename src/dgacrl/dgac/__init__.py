"""Dynamics-Guided Action Correction (paper Alg. 1): retrieval, candidate generation and selection, and the
TorchRL ``DGACTransform`` that relabels failed windows (docs/dgac.md).

```python
from dgacrl.dgac import DGACConfig, DGACTransform
dgac = DGACTransform(policy, dynamics, value, DGACConfig(n_candidates=16, selection="max"))
dgac.set_reference(succ_windows)          # D_succ windows [M]
repaired = dgac(failed_windows)           # [B]: action_chunk relabeled where td["repaired"]
rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n), transform=dgac)   # relabels on sample()
# on a buffer of collector frames (SliceSampler): Compose(FrameWindows(H', H, instruction_id=i), dgac)
```
"""

from dgacrl.dgac.frame_windows import FrameWindows
from dgacrl.dgac.retrieval import SIMILARITIES, Similarity, make_similarity, recoverable, retrieve, value_topk
from dgacrl.dgac.selection import SELECTIONS, TRANSFORM_MODES, valid_selections
from dgacrl.dgac.transform import EMPTY_BANK, DGACConfig, DGACTransform

__all__ = [
    "EMPTY_BANK",
    "SELECTIONS",
    "SIMILARITIES",
    "TRANSFORM_MODES",
    "DGACConfig",
    "DGACTransform",
    "FrameWindows",
    "Similarity",
    "make_similarity",
    "recoverable",
    "retrieve",
    "valid_selections",
    "value_topk",
]

"""The policy-improvement methods of the paper's comparison, as data on one shared loop.

| name   | loop | failed states              | policy extraction                          |
|--------|------|----------------------------|--------------------------------------------|
| bc     | no   | —                          | Expert BC on the demos (I = 1)             |
| awr    | yes  | kept as rolled out         | AWR: flow BC weighted by exp(A/β), clipped |
| recap  | yes  | kept as rolled out         | RECAP: I = 1[A > ε70] conditioning + CFG   |
| dgac   | yes  | DGAC repair (select max)   | CFGRL: I = 1[A > ε70] conditioning + CFG   |
| v1–v5  | yes  | DGAC ablations: none, reference copy, random, median, min candidate |

N methods × M tasks cost O(N + M): a method names a repair selection and an extraction; the loop does
the rest.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Method:
    name: str
    loop: bool  # run the self-improvement iterations
    repair: str | None  # DGAC selection mode (None: no DGAC)
    extraction: str  # "bc" | "awr" | "cfgrl"
    description: str


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("bc", False, None, "bc", "Expert BC: the policy trained on the 25 demos, no self-improvement"),
    Method("awr", True, None, "awr", "AWR: advantage-weighted flow BC on D_succ ∪ D_fail"),
    Method("recap", True, None, "cfgrl", "RECAP: advantage-conditioned extraction on D_succ ∪ D_fail, no repair"),
    Method("dgac", True, "max", "cfgrl", "Ours: DGAC repairs failed states, CFGRL on D_succ ∪ D_repair"),
    Method("v1", True, "none", "cfgrl", "V1: DGAC pipeline without correction (repair disabled)"),
    Method("v2", True, "reference", "cfgrl", "V2: copy the retrieved reference action chunk"),
    Method("v3", True, "random", "cfgrl", "V3: a random composed candidate"),
    Method("v4", True, "median", "cfgrl", "V4: the median-value candidate"),
    Method("v5", True, "min", "cfgrl", "V5: the minimum-value candidate"),
)}


def get_method(name: str) -> Method:
    if name not in METHODS:
        raise ValueError(f"Unknown method={name!r}; choose one of {', '.join(METHODS)}.")
    return METHODS[name]

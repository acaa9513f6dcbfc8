"""The policy-improvement methods of the paper's comparison, as data on one shared loop.

| name        | loop | failed states              | policy extraction                          |
|-------------|------|----------------------------|--------------------------------------------|
| bc          | no   | —                          | Expert BC on the demos (I = 1)             |
| bc_matched  | no   | —                          | Expert BC, as many updates as a loop's BC stage + extractions (control) |
| filtered_bc | yes  | dropped                    | plain BC on D_succ (demos + successful rollouts, I = 1): RoboCat-style success filtering (control) |
| awr    | yes  | kept as rolled out         | AWR: flow BC weighted by exp(A/β), clipped |
| recap  | yes  | kept as rolled out         | RECAP: I = 1[A > ε70] conditioning + CFG   |
| dgac   | yes  | DGAC repair (select max)   | CFGRL: I = 1[A > ε70] conditioning + CFG   |
| v1–v5  | yes  | DGAC ablations: none, reference copy, random, median, min candidate |

N methods × M tasks cost O(N + M): a method names a repair selection, an extraction, the data it extracts
from and its BC budget; the loop does the rest. The two controls separate a loop's gain from more training
(``bc_matched``) and from merely keeping the successes (``filtered_bc``).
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
    #: extraction data: "all" = D_succ ∪ D_fail (D_repair where repaired) | "success" = D_succ | "repair" = D_succ ∪
    #: the repaired windows of D_repair (the failed states that were not relabeled are left out)
    data: str = "all"
    matched_bc: bool = False  # the BC stage gets the policy updates of a loop run (``loop_policy_updates``)

    @property
    def uses_values(self) -> bool:
        """Whether the iterations need f and V (fine-tuned, cross-fitted, labeling the windows): DGAC's repair and
        the advantage-based extractions do; success-filtered BC does not, and skips them."""
        return (self.repair is not None and self.repair != EXPERT_REPAIR) or self.extraction != "bc"

    def bc_steps(self, profile) -> int:
        """Policy updates of the BC stage: ``profile.bc_steps``, or a whole loop's with ``matched_bc``."""
        return loop_policy_updates(profile) if self.matched_bc else profile.bc_steps


#: ``Method.repair`` of the DAgger ceiling: the scripted expert relabels the failed states instead of DGAC
EXPERT_REPAIR = "expert"


def extraction_steps(profile) -> int:
    """Policy updates of one iteration's extraction (the BC stage's budget, as in the paper)."""
    return profile.bc_steps


def loop_policy_updates(profile) -> int:
    """Policy updates of a loop run: the BC stage + ``profile.iterations`` extractions."""
    return profile.bc_steps + profile.iterations * extraction_steps(profile)


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("bc", False, None, "bc", "Expert BC: the policy trained on the demos (profile.demos), no self-improvement"),
    Method("bc_matched", False, None, "bc", "Compute-matched BC: the demos alone, for as many policy updates as "
           "the loop's BC stage and extractions add up to", matched_bc=True),
    Method("filtered_bc", True, None, "bc", "Success-filtered BC (RoboCat-style): each iteration adds the "
           "successful rollouts to D_succ (I = 1) and retrains by plain BC; no advantage, no repair", data="success"),
    Method("awr", True, None, "awr", "AWR: advantage-weighted flow BC on D_succ ∪ D_fail"),
    Method("recap", True, None, "cfgrl", "RECAP: advantage-conditioned extraction on D_succ ∪ D_fail, no repair"),
    Method("dgac", True, "max", "cfgrl", "Ours: DGAC repairs failed states, CFGRL on D_succ ∪ D_repair"),
    Method("v1", True, "none", "cfgrl", "V1: DGAC pipeline without correction (repair disabled)"),
    Method("v2", True, "reference", "cfgrl", "V2: copy the retrieved reference action chunk"),
    Method("v3", True, "random", "cfgrl", "V3: a random composed candidate"),
    Method("v4", True, "median", "cfgrl", "V4: the median-value candidate"),
    Method("v5", True, "min", "cfgrl", "V5: the minimum-value candidate"),
    Method("dagger", True, EXPERT_REPAIR, "bc", "DAgger ceiling (simulation only, not a method): the scripted "
           "expert's chunk at every failed state DGAC would repair (improve/oracle.py, resumed where the demos would "
           "be), plain BC on D_succ ∪ D_repair: what a perfect relabeler of the loop's failed states gives",
           data="repair"),
)}


def get_method(name: str) -> Method:
    """``METHODS[name]``; an unknown name raises ``ValueError`` listing the methods."""
    if name not in METHODS:
        raise ValueError(f"Unknown method={name!r}; choose one of {', '.join(METHODS)}.")
    return METHODS[name]

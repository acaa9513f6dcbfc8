"""Neural models of dgacrl (flow-matching policy / dynamics heads) and their pure math helpers."""

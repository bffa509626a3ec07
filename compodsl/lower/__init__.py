"""Torch lowering: layer implementations, the ModuleBank, world policies,
grouped multi-world execution, embedding arithmetic and losses.

Stages, one module each: `layers` (layer kind -> nn.Module), `bank` (one
network per (DoV, value)), `policy` (a world's module DAG by identity),
`grouped` (mixed-world batches), `arith` (expressions -> tensor ops),
`losses` (constraints -> losses).
"""

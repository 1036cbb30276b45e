"""The SAC learner room: torchrl networks and loss, frame replay, the learner core, its accounting
(counters, streams, lag, metrics) and its process.

Imports only ``proto`` of ours (never ``actors`` or ``services``).
"""

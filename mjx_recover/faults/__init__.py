"""Faults: the paper's whole-episode detector, the damaged plant, the residual detector and the hypothesis bank."""

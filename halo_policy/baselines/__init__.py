"""What the paper's baselines need beyond the network: inputs computed from a stored episode or the
live env (the object centres of `sam2act_pp`, the camera text of `remember`). It stands above the
simulator, the data and the question generator, so that the network (`models/`) needs none of them.
"""

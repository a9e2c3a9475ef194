"""The torch stage of LaserNet: training data, network, loss, training, export, evaluation.

``model_export.data`` (the KITTI reader and the simulator) is numpy-only, so simulating and
evaluating work in a serving install without torch; only the network, loss, training and export
modules import torch.
"""

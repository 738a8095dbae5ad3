"""mobile-nn: neural trajectory-tracking control of a differential-drive robot.

A PyTorch reimplementation of "Neural Controller for Nonholonomic Mobile Robot System
Based on Position and Orientation Predictor": a modified Elman predictor identified
offline, and an MLP controller trained online through it.
"""
__version__ = "0.1.0"

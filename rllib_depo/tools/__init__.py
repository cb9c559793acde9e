"""The workflow around the algorithm: command line, YAML tuned examples, runs through
Tune, checkpoint evaluation and video, plotting, export.

It imports the core (`rllib_depo`); the core never imports it.
"""

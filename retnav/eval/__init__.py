"""Evaluation of trained networks: error by distance group, box plots, reports."""

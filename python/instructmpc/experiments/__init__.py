"""Experiments of the paper, one module each, runnable from the command line."""

"""Experiment code of the studies beside the method (the 2-D toy of the paper's Figure 2)."""

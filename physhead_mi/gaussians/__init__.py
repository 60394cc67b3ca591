"""physhead_mi.gaussians"""

"""physhead_mi.eval"""

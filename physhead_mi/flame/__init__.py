"""physhead_mi.flame"""

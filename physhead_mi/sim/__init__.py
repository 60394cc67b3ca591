"""physhead_mi.sim"""

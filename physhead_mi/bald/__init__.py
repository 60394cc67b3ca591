"""physhead_mi.bald"""

"""physhead_mi.optim"""

"""physhead_mi.data"""

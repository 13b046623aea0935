"""real_arm"""

"""dell_rl.objectives"""

"""dell_rl.expert"""

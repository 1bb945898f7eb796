"""dell_rl.lifelong"""

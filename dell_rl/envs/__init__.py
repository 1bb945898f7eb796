"""dell_rl.envs"""

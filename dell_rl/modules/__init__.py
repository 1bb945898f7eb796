"""dell_rl.modules"""

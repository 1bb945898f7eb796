"""dell_rl.evaluation"""

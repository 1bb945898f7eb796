"""dell_rl.study"""

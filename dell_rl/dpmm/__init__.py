"""dell_rl.dpmm"""

"""dell_rl.collectors"""

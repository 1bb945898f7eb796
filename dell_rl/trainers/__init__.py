"""dell_rl.trainers"""

"""Campaigns of many runs: the evaluation grids (paper, human, hard), the fault campaign, the replay data and
corpus, their statistics, and the one executor, run store, atomic writer and progress bar they share.
"""

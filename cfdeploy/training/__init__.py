"""Training and export of the learned controllers (the ``train`` extra: torch, stable-baselines3, gymnasium).

Nothing here is imported by flying or simulating; torch is imported only
inside the functions that need it.
"""

"""Reinforcement-learning components: policies, training loops and the CBF shield."""

"""Analysis of recordings: metrics, figures and replay of the controllers."""

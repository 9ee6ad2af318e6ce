"""The real-time flight service: a sans-I/O core and a thin asyncio shell.

Never imports torch or casadi.
"""

"""jamesd.planner"""

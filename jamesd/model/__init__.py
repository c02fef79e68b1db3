"""jamesd.model"""

"""jamesd.can"""

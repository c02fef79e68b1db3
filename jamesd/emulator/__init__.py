"""jamesd.emulator"""

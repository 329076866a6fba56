"""The device runtime: numpy, OpenCV and an inference engine; never torch.

Every module under ``meter_edge.runtime`` keeps to Python 3.8 syntax (JetPack 4.6 boards) and
imports nothing from the torch side of the package (a test parses the imports).
"""

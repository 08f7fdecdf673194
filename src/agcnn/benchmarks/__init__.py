"""Benchmarks of the deployment path and of training, each a command whose JSON is committed under results/:

latency.py   ``agcnn benchmark``: model-only and end-to-end latency, tight and interleaved, streaming, throughput
scaling.py   ``agcnn benchmark --scaling / --sparse-accuracy``: latency and memory against N, dense and sparse graphs
training.py  ``agcnn benchmark --training``: a training epoch's arithmetic against its measured time
"""

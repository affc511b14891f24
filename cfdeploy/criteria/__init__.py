"""The criteria a controller is judged by: acceptance, the study's figures and bound, the flight targets, the training cost J.

Training (checkpoint selection), the study (bench, tables, sweeps) and the command line judge by these;
nothing here imports training or the study.
"""

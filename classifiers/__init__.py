"""Difficulty classifiers (CNN, ResNet-18, few-shot VLM, LoRA VLM) and their artifacts.

A library: it knows nothing of the web app, the database or the `policy` package.
"""

"""Tests for FlowCritic: each equation against a brute-force version, env semantics against
Gymnasium itself, the Go2 model and deploy loop, and end-to-end smoke runs.

Run: python -m pytest -q test_flowcritic.py
"""
import numpy as np
import pytest
import torch

# ===================================================================== flowcritic.py (core)

# ===================================================================== envs.py (benchmarks)

# ===================================================================== envs.py (Go2)

# ===================================================================== go2_deploy.py

# ===================================================================== toy.py

"""Fixtures for the training tests."""

from __future__ import annotations

import pytest

from training.fakes import FakeAgent


@pytest.fixture
def fake_agent_factory():
    return FakeAgent

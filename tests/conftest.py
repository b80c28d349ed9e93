"""Test-session order: the files with end-to-end tests (marker ``e2e``: minutes each) first, so that
with pytest-xdist (``make test``) the short files fill the workers' time at the end instead of one
long file running alone after the others. Each file stays in one piece (its module fixtures run once)."""


def pytest_collection_modifyitems(session, config, items):
    slow = {item.path for item in items if item.get_closest_marker("e2e") is not None}
    items.sort(key=lambda item: item.path not in slow)  # stable: the order within each group is kept

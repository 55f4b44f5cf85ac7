"""The suite's tiers: each test in exactly one, and no unit test bound to the wall clock."""

#: The tier markers (pytest markers; ``make test-unit`` and friends select one each).
TIERS = ('unit', 'node', 'system')


def tier_problems(items) -> list[str]:
    """
    Return what is wrong with the tiers of the collected ``items`` (empty: nothing).

    Each test needs exactly one tier marker, so that the tiers select the whole suite between
    them; a unit test runs on made-up time, so it has no ``timing`` marker
    (``tools/run_tests.sh -m unit`` runs no timing part).
    """
    wrong = []
    for item in items:
        tiers = {m.name for m in item.iter_markers() if m.name in TIERS}
        if len(tiers) != 1:
            wrong.append(f'{item.nodeid}: tiers {sorted(tiers) or "none"}')
        elif 'unit' in tiers and item.get_closest_marker('timing') is not None:
            wrong.append(f'{item.nodeid}: unit and timing (a unit test runs on made-up time)')
    return wrong

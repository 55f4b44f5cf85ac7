#!/usr/bin/env python3
"""
Install requirement files into this interpreter's environment (``make setup``).

With uv when it can be had (a few times quicker than pip: parallel, from its own cache),
else with pip. uv does not read pip's configuration, so it is given the indexes, find-links,
constraints and certificate that pip is configured with (``pip config list``): both
resolve from the same places, and uv takes the best match across the indexes as pip does.
Any failure of uv falls back to pip, which then installs exactly as it always did.

Usage: ``python tools/install_requirements.py -r requirements.txt [-r more.txt ...]``
"""

from __future__ import annotations

import os
import shlex
import subprocess
import sys

#: pinned as requirements.txt is: the options below are this version's
UV_REQUIREMENT = 'uv==0.13.15'
#: pip's option -> uv's, for the options that say where the packages come from
LOCATION_OPTIONS = {'index-url': '--index-url', 'extra-index-url': '--extra-index-url',
                    'find-links': '--find-links', 'constraint': '--constraint'}


def pip(*args: str) -> subprocess.CompletedProcess:
    """Run this interpreter's pip quietly; its completed process."""
    return subprocess.run([sys.executable, '-m', 'pip', '--disable-pip-version-check',
                           *args], capture_output=True, text=True)


def pip_configuration() -> dict[str, str]:
    """Return pip's configured values by key (an environment variable wins over a file)."""
    listed = pip('config', 'list')
    values: dict[str, str] = {}
    from_env: dict[str, str] = {}
    for line in listed.stdout.splitlines():
        scope_key, _, value = line.partition('=')
        scope, _, key = scope_key.rpartition('.')
        value = value.strip().strip('\'"')
        (from_env if scope == ':env:' else values)[key] = value
    return {**values, **from_env}


def uv_arguments(config: dict[str, str]) -> list[str]:
    """Translate pip's package locations into ``uv pip install`` options."""
    out = ['--index-strategy', 'unsafe-best-match']
    if config.get('no-index', '').lower() in ('1', 'true', 'yes', 'on'):
        out.append('--no-index')
    for key, option in LOCATION_OPTIONS.items():
        for value in shlex.split(config.get(key, '')):
            out += [option, value]
    return out


def install_with_uv(requirements: list[str]) -> str:
    """Install with uv; return '' on success, else why not (pip takes over)."""
    config = pip_configuration()
    got = pip('install', '-q', UV_REQUIREMENT)
    if got.returncode != 0:
        return f'uv not installable: {got.stderr.strip().splitlines()[-1:]}'
    env = dict(os.environ)
    if config.get('cert'):
        env.setdefault('SSL_CERT_FILE', config['cert'])
    uv = os.path.join(os.path.dirname(sys.executable), 'uv')
    # copies, not links into uv's cache: tools/fix_ros_wheels.py rewrites the CMake files of
    # this venv in place, which through a hardlink rewrote the cache for every later venv
    command = [uv, 'pip', 'install', '--quiet', '--compile-bytecode', '--link-mode', 'copy',
               '--python', sys.executable, *uv_arguments(config), *requirements]
    done = subprocess.run(command, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        return f'uv failed: {done.stderr.strip()[-500:]}'
    return ''


def main(argv: list[str]) -> int:
    if not argv or len(argv) % 2 or any(a != '-r' for a in argv[::2]):
        print(__doc__.strip().splitlines()[-1], file=sys.stderr)
        return 2
    why = install_with_uv(argv)
    if not why:
        return 0
    print(f'install_requirements: {why}; installing with pip', file=sys.stderr)
    return subprocess.call([sys.executable, '-m', 'pip', 'install',
                            '--disable-pip-version-check', '-q', *argv])


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))

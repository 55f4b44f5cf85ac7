#!/usr/bin/env python3
"""
Fix up the ROS 2 Jazzy PyPI wheels so CMake can use them (idempotent).

The wheels' exported CMake files (``<prefix>/share/*/cmake/*.cmake``) name the
manylinux build prefix ``/opt/python/cp311-cp311`` for the Python and NumPy
include directories.  Those paths exist only in the build image, so CMake stops with
"includes non-existent path".  This rewrites them to the running interpreter's
include directory and site-packages, in those files only.

Run it with the venv's python:  ``.venv/bin/python tools/fix_ros_wheels.py``
"""
import glob
import os
import sys
import sysconfig

BUILD_PREFIX = '/opt/python/cp311-cp311'


def replacements():
    paths = sysconfig.get_paths()
    return [
        (BUILD_PREFIX + '/include/python3.11', paths['include']),
        (BUILD_PREFIX + '/lib/python3.11/site-packages', paths['purelib']),
    ]


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    prefix = argv[0] if argv else sys.prefix
    files = glob.glob(os.path.join(prefix, 'share', '*', 'cmake', '*.cmake'))
    changed = 0
    for path in files:
        with open(path, encoding='utf-8') as f:
            text = f.read()
        if BUILD_PREFIX not in text:
            continue
        new = text
        for old, repl in replacements():
            new = new.replace(old, repl)
        if new != text:
            with open(path, 'w', encoding='utf-8') as f:
                f.write(new)
            changed += 1
    left = [p for p in files if BUILD_PREFIX in open(p, encoding='utf-8').read()]
    if left:
        print('fix_ros_wheels: %s still named in: %s' % (BUILD_PREFIX, ', '.join(left)),
              file=sys.stderr)
        return 1
    print('fix_ros_wheels: %d of %d CMake files rewritten under %s'
          % (changed, len(files), prefix))
    return 0


if __name__ == '__main__':
    sys.exit(main())

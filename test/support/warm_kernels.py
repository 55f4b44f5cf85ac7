"""
Compile the package's numba kernels into the on-disk cache, once, before the suite runs.

``make setup`` runs it (``python test/support/warm_kernels.py DIR``, once per DIR). numba keys
its cache on the path a kernel's module was imported from, and a fresh clone imports the
package from two: the source tree (the tests' own process, run from the repository) and
``build/piezoworm_ros`` (the installed executables, through colcon's symlink). Without
this, the first processes of a run compile the same kernels side by side (an axis node
cold: 12 s to ready instead of 4.5 s), which on two cores is time every other test waits.
``DIR`` goes first on ``sys.path``: the package is imported from there.
"""
import sys

if __name__ == '__main__':
    sys.path.insert(0, sys.argv[1])

    import numpy as np
    from piezoworm_ros.core.axis.limits import LoopLimits
    from piezoworm_ros.core.axis.loop import AxisLoop
    from piezoworm_ros.core.backends.sim import SimulatedBackend
    from piezoworm_ros.core.model.params import AxisParameters
    from piezoworm_ros.core.simulation import AxisSimulation
    from piezoworm_ros.emulator.device import DeviceEmulator
    from piezoworm_ros.lab import bench

    params = AxisParameters()
    # what an axis node compiles at start-up: the controller, the reference, the plant
    loop = AxisLoop(SimulatedBackend(params, seed=0), params, LoopLimits(), name='warm')
    loop.warm_up()
    loop.step(100, ros_time_at_start=0.0)
    # the device emulator's channel loop: its constructor runs a scratch one
    DeviceEmulator(['x', 'y'], port=0)      # its socket ends with this process
    # the in-process simulations: one axis (of the core's tests), the stage (the benchmark)
    AxisSimulation(params, seed=0).run(np.zeros(100))
    bench.run_regime(params, 'nm', quick=True)
    import piezoworm_ros
    print(f'warm_kernels: compiled for {piezoworm_ros.__file__}')

"""A closed loop of two FMUs without ddabs: the plant (the Reference FMU StateSpace, FMI 3.0,
set up as examples/fmu/statespace.map.toml says) and a controller FMU from `ddabs compile --to
fmu` (FMI 2.0), stepped by FMPy; the controller FMU is validated by FMPy first.

usage: closed_loop_fmus.py PLANT.fmu CONTROLLER.fmu X0 X1 STEPS
prints one line per step: k x_0 x_1 status guarantee u_0 (stops at the first status that is not 0)
"""
import sys, shutil, tempfile
import fmpy
from fmpy import read_model_description, extract
from fmpy.fmi2 import FMU2Slave
from fmpy.fmi3 import FMU3Slave
from fmpy.validation import validate_fmu

plant_path, ctl_path, x0, x1, steps = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5])
problems = validate_fmu(ctl_path)
if problems:
    print("INVALID", problems); sys.exit(2)
tau = 0.1
cmd = read_model_description(ctl_path)
cdir = extract(ctl_path)
cvr = {v.name: v.valueReference for v in cmd.modelVariables}
ctl = FMU2Slave(guid=cmd.guid, unzipDirectory=cdir, modelIdentifier=cmd.coSimulation.modelIdentifier, instanceName='ctl')
ctl.instantiate()
ctl.setupExperiment(startTime=0.0)
ctl.enterInitializationMode()
ctl.exitInitializationMode()
pmd = read_model_description(plant_path)
pdir = extract(plant_path)
pvr = {v.name: v.valueReference for v in pmd.modelVariables}

def plant_step(x, u):
    # one sample from a fresh instance, as the adapter of examples/fmu/statespace.map.toml does
    p = FMU3Slave(guid=pmd.instantiationToken, unzipDirectory=pdir, modelIdentifier=pmd.coSimulation.modelIdentifier, instanceName='plant')
    p.instantiate(visible=False, loggingOn=False, eventModeUsed=True, earlyReturnAllowed=False)
    p.enterConfigurationMode()
    p.setUInt64([pvr['n'], pvr['m'], pvr['r']], [2, 1, 1])
    p.exitConfigurationMode()
    p.enterInitializationMode()
    p.setFloat64([pvr['A']], [0.0, 1.0, -2.0, -0.5])
    p.setFloat64([pvr['B']], [0.0, 1.0])
    p.setFloat64([pvr['u']], list(u))
    p.exitInitializationMode()
    p.setFloat64([pvr['x']], list(x))
    p.enterStepMode()
    p.doStep(currentCommunicationPoint=0.0, communicationStepSize=tau)
    y = p.getFloat64([pvr['x']], nValues=2)
    p.terminate(); p.freeInstance()
    return list(y)

x = [x0, x1]
for k in range(steps + 1):
    ctl.setReal([cvr['x_0'], cvr['x_1']], x)
    u = ctl.getReal([cvr['u_0']])
    status, mode = ctl.getInteger([cvr['status'], cvr['mode']])
    g = ctl.getBoolean([cvr['guarantee']])[0]
    print(k, repr(x[0]), repr(x[1]), status, int(g), repr(u[0]))
    if status != 0:
        break
    ctl.doStep(currentCommunicationPoint=k * tau, communicationStepSize=tau)
    x = plant_step(x, u)
ctl.terminate(); ctl.freeInstance()

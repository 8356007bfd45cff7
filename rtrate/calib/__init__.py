"""Laboratory calibration of the device from recorded logs (``rtrate calibrate``, ...).

    logdata     log → decoded samples (as replay decodes them) → uniform time series
    signal      centred Savitzky–Golay smoothing/derivative, rest windows, LS statistics
    model       the temperature-corrected container model (eqs. 31, 34) along recorded data
    fit         K and h_i·S_i from a calibration run (dynamic fit, fill mass balance)
    conductance sonic conductance C (and b) of a valve from an isothermal vent (eq. 27)
    thermal     gas temperature at valve closures (eq. 26), thermal time constant, h_i·S_i
    configwrite fitted values into a config YAML, line by line (comments survive)
    labsim      a container-with-valve laboratory plant for validation (not the brake)
    cli, plots  the subcommands and their figures

Everything inside is SI; see docs/CALIBRATION.md for the methods and their limits.
"""

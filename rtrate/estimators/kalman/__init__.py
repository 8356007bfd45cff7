"""The temperature-correcting Kalman estimator (``estimator.kind: kalman``).

``estimator`` is the Estimator the pipeline calls, ``core`` its fixed-shape EKF step in
plain floats, ``model`` the container's process model, ``health`` the input checks and
status, ``prior`` where the filter starts, ``params`` its configuration, ``pitime`` the
shift of p_i to the PI sample's own time, ``reference`` the same filter on filterpy.
"""

// Shared settings of the paper reproduction scripts (imported as `common`).

/// The velocity maps: those fitted earlier in this run (characterize.rhai writes
/// <run>/maps.json), else the shipped maps of the simulated platform.
fn maps() {
    let fitted = run_dir() + "/maps.json";
    if file_exists(fitted) { load_map(fitted) } else { load_map("../../characterization/maps/isir-robotex-sim.json") }
}

/// Trial options shared by every experiment: sensor, speed and trial count from --set.
fn options(experiment, path) {
    #{
        experiment: experiment,
        path: path,
        maps: maps(),
        sensor: param("sensor", "sem"),
        scan_mode: param("scan_mode", 1),
        controller: #{ desired_speed_um_s: param("speed_um_s", 3.0) },
    }
}

/// Prints the mean of the per-trial metrics of `results` (the array trials() returns).
fn summarize(name, results) {
    let n = results.len();
    let err = 0.0; let worst = 0.0; let speed = 0.0; let rho = 1e9; let done = 0; let dur = 0.0;
    for r in results {
        err += r.mean_err_um; speed += r.mean_speed_um_s; dur += r.duration_s;
        if r.max_err_um > worst { worst = r.max_err_um; }
        if r.min_rho_um < rho { rho = r.min_rho_um; }
        if r.outcome == "completed" { done += 1; }
    }
    print(`${name}: ${done}/${n} completed, mean error ${err / n} µm, worst ${worst} µm, mean speed ${speed / n} µm/s, min rho ${rho} µm, mean duration ${dur / n} s`);
}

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

/// Prints the summary of `results` (the array trials() returns): outcome counts, mean and
/// worst error, speed, min ρ ("–" without obstacles), end distance, duration.
fn summarize(name, results) {
    print(`${name}: ${trials_summary(results)}`);
}

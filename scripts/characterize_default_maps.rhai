// Regenerates the shipped velocity maps of the simulated platform:
//   cargo run --release -- run scripts/characterize_default_maps.rhai --seed 1
// Full paper grid (x and y, both directions, f ∈ {1,3,…,19,20} Hz × a ∈ {35,40,60,80,90} V), then a
// cross-validated polynomial fit per axis and direction (paper §III, Fig. 2). The map file lands in
// characterization/maps/ (override with --set out=PATH, relative to this script's folder).
let out = param("out", "../characterization/maps/isir-robotex-sim.json");
let n = sweep(#{}, #{ source: param("source", "truth"), rate_hz: param("rate_hz", 10.0) });
let maps = fit_map("sweep", #{});
maps.save(out);
maps.save();                                  // a copy in the run folder
for s in maps.summary() {
    print(`${s.axis} ${s.direction}: degree ${s.deg_a},${s.deg_f}, rmse ${s.rmse_um_s} µm/s, R² ${s.r2}`);
}
print(`${n} operating points → ${out}`);

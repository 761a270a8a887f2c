// Paper §III, Fig. 2: velocity characterization of x and y over the paper's grid, both
// directions, and a polynomial fit per axis and direction. Writes <run>/maps.json, which the
// trial scripts of the same run then use.
let n = sweep(#{}, #{ source: param("sweep_source", "sem"), scan_mode: param("scan_mode", 1) });
let maps = fit_map("sweep", #{});
maps.save();
for s in maps.summary() {
    print(`map ${s.axis} ${s.direction}: degree ${s.deg_a},${s.deg_f}, rmse ${s.rmse_um_s} µm/s, R² ${s.r2}`);
}
print(`characterization: ${n} operating points`);

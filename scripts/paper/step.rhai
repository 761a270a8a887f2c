// Paper §VII: a 100 µm step at 3 µm/s (≈ 33 s).
import "lib/common" as common;

let step = path(#{ kind: "line", start_um: [0, 0], end_um: [100, 0] });
let results = trials(param("step_trials", 1), common::options("step", step));
common::summarize("step", results);

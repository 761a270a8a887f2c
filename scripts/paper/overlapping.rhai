// Beyond the paper: two obstacles whose safety discs overlap, on a straight line (the paper
// excludes this case). The probe must complete the path without collision or deadlock.
import "lib/common" as common;

let line = path(#{ kind: "line", start_um: [0, 0], end_um: [300, 0] });
let opts = common::options("overlapping", line);
opts.obstacles = [obstacle([140, 4], 18, 20), obstacle([170, -6], 18, 20)];
let results = trials(param("trials", 10), opts);
common::summarize("overlapping", results);

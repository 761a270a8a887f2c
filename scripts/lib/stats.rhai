// Small statistics helpers shared by scripts: `import "lib/stats" as stats;`

/// Least-squares line through (xs[i], ys[i]): #{ slope, intercept, r2 }.
fn linear_fit(xs, ys) {
    let n = xs.len();
    if n < 2 || n != ys.len() {
        throw `linear_fit needs two arrays of the same length >= 2, got ${n} and ${ys.len()}`;
    }
    let mx = 0.0;
    let my = 0.0;
    for i in 0..n { mx += xs[i]; my += ys[i]; }
    mx /= n;
    my /= n;
    let sxx = 0.0;
    let sxy = 0.0;
    let syy = 0.0;
    for i in 0..n {
        let dx = xs[i] - mx;
        let dy = ys[i] - my;
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
    }
    let slope = sxy / sxx;
    let r2 = if syy > 0.0 { (sxy * sxy) / (sxx * syy) } else { 1.0 };
    #{ slope: slope, intercept: my - slope * mx, r2: r2 }
}

/// Mean of an array of numbers.
fn mean(xs) {
    let s = 0.0;
    for x in xs { s += x; }
    s / xs.len()
}

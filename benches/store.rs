//! Run-store benchmarks: writing a 1,000,000-row, 10-column float table atomically (zstd, full
//! statistics, key-value metadata, fsync + rename), and reading it back.

use criterion::{criterion_group, criterion_main, Criterion};
use nanompc::store::parquet;
use polars::prelude::*;
use std::collections::BTreeMap;
use std::time::Duration;

fn table(rows: usize, cols: usize) -> DataFrame {
    let columns: Vec<Column> = (0..cols)
        .map(|c| {
            // Smooth, measurement-like signals (not constant: compression must work for it).
            let v: Vec<f64> = (0..rows)
                .map(|i| (i as f64 * 1e-3 * (c + 1) as f64).sin() * 100.0 + i as f64 * 1e-4)
                .collect();
            Column::new(format!("col{c}_um").into(), v)
        })
        .collect();
    DataFrame::new(rows, columns).unwrap()
}

fn bench_store(c: &mut Criterion) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("big.parquet");
    let md = BTreeMap::from([("nanompc.table".to_string(), "big".to_string())]);
    let mut df = table(1_000_000, 10);
    let mut g = c.benchmark_group("store");
    g.sample_size(10).measurement_time(Duration::from_secs(8));
    g.bench_function("write_1m_rows_10_f64_cols", |b| {
        b.iter(|| parquet::write_atomic(&mut df, &path, &md).unwrap())
    });
    g.bench_function("read_1m_rows_10_f64_cols", |b| {
        b.iter(|| parquet::read_file(&path).unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench_store);
criterion_main!(benches);

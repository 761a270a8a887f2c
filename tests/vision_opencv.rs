//! The OpenCV backend (`--features opencv`) agrees with the pure-Rust one on the same frames:
//! same `TM_CCOEFF_NORMED` scores, hence the same sub-pixel tip positions.
#![cfg(feature = "opencv")]

use nanompc::feedback::TEMPLATE_SIZE_PX;
use nanompc::vision::{
    Localizer, LocalizerConfig, OpenCvMatcher, PureRustMatcher, SceneConfig, ScoreMap,
    SearchRegion, Sem, SemConfig, TemplateMatcher,
};

/// Issue 4: the two backends agree within 0.05 px.
const AGREEMENT_PX: f64 = 0.05;
/// Scores agree to float precision (f32 accumulation order differs between the backends).
const SCORE_TOL: f32 = 1e-3;

fn sem(seed: u64, sigma: f64) -> Sem {
    let cfg = SemConfig {
        seed,
        noise_sigma: Some(sigma),
        ..Default::default()
    };
    Sem::new(
        cfg,
        SceneConfig {
            seed,
            ..Default::default()
        },
    )
    .unwrap()
}

#[test]
fn opencv_and_rust_backends_agree_on_positions_and_scores() {
    for masked in [true, false] {
        let mut worst = 0.0f64;
        for k in 0..12u64 {
            let mut m = sem(k, [0.02, 0.05, 0.1][k as usize % 3]);
            let template = if masked {
                m.probe_template(TEMPLATE_SIZE_PX, TEMPLATE_SIZE_PX)
                    .unwrap()
            } else {
                m.probe_template_with_band(TEMPLATE_SIZE_PX, TEMPLATE_SIZE_PX, None)
                    .unwrap()
            };
            let xy = [k as f64 * 7.3 - 40.0, 25.0 - k as f64 * 4.1];
            let frame = m.render_static(xy, 0.0).unwrap();
            let mut rust = Localizer::with_matcher(
                template.clone(),
                Box::new(PureRustMatcher::default()),
                LocalizerConfig::default(),
            )
            .unwrap();
            let mut cv = Localizer::with_matcher(
                template.clone(),
                Box::new(OpenCvMatcher),
                LocalizerConfig::default(),
            )
            .unwrap();
            let a = rust.localize(&frame, None).unwrap();
            let b = cv.localize(&frame, None).unwrap();
            assert_eq!(a.status, b.status, "frame {k}");
            let d = (a.x_px - b.x_px).hypot(a.y_px - b.y_px);
            worst = worst.max(d);
            assert!(
                d <= AGREEMENT_PX,
                "frame {k} (masked {masked}): {a:?} vs {b:?}"
            );
            // Score maps over a region agree too.
            let region =
                SearchRegion::around_tip(&frame, &template, [a.x_px, a.y_px], 6.0).unwrap();
            let (mut sa, mut sb) = (ScoreMap::default(), ScoreMap::default());
            PureRustMatcher::default()
                .match_region(&frame, &template, region, &mut sa)
                .unwrap();
            OpenCvMatcher
                .match_region(&frame, &template, region, &mut sb)
                .unwrap();
            for (x, y) in sa.scores.iter().zip(&sb.scores) {
                assert!((x - y).abs() <= SCORE_TOL, "scores {x} vs {y}");
            }
        }
        eprintln!("masked {masked}: worst backend difference {worst:.4} px");
    }
}

//! Script access to the microscope side: configure the simulated SEM, capture frames from a stage
//! (a raster scan while the stage moves), save and load frames, replay a folder of recorded
//! frames, watch a folder for live frames (`folder_source`), localize the probe by template
//! matching (rows of the `localization` table), and detect obstacles as covering discs.

use super::args::{self, fail, lib_err, Options, RhaiResult};
use super::session::SessionRef;
use super::stage::{derived_seed, StageHandle};
use super::trial::ObstacleHandle;
use super::ScriptModule;
use crate::geometry::Obstacle;
use crate::vision::tables::{localization_frame, LOCALIZATION_TABLE};
use crate::vision::{
    detect_obstacles, BitDepth, DetectionConfig, Frame, FrameSource, Localizer, LocalizerConfig,
    Measurement, Particle, ReplayConfig, ReplayFolder, SceneConfig, Sem, SemConfig, Template,
};
use rhai::{Array, Dynamic, Engine, Map};
use std::cell::RefCell;
use std::rc::Rc;

#[derive(Clone)]
pub struct SemHandle(pub Rc<RefCell<Sem>>);

#[derive(Clone)]
pub struct ImageHandle(pub Rc<Frame>);

#[derive(Clone)]
pub struct LocalizerHandle(pub Rc<RefCell<Localizer>>);

#[derive(Clone)]
pub struct ReplayHandle(pub Rc<RefCell<ReplayFolder>>);

#[derive(Clone)]
pub struct FolderHandle(pub Rc<RefCell<crate::vision::FolderSource>>);

#[derive(Clone)]
pub struct RecorderHandle(pub Rc<RefCell<crate::vision::FrameRecorder>>);

fn measurement_map(m: &Measurement) -> Map {
    let mut out = Map::new();
    for (k, v) in [
        ("t_s", m.t_s),
        ("x_px", m.x_px),
        ("y_px", m.y_px),
        ("x_um", m.x_um),
        ("y_um", m.y_um),
        ("score", m.score),
    ] {
        out.insert(k.into(), v.into());
    }
    out.insert("status".into(), m.status.as_str().into());
    let opt = |v: Option<f64>| v.map_or(Dynamic::UNIT, Dynamic::from);
    out.insert("x_true_um".into(), opt(m.x_true_um));
    out.insert("y_true_um".into(), opt(m.y_true_um));
    out
}

const SEM_EXTRA: &[&str] = &["particles", "scene_seed"];

fn make_sem(session: &SessionRef, opts: Map) -> RhaiResult<SemHandle> {
    // SemConfig fields come straight from the map (serde, unknown keys rejected); `particles`
    // ([[x_um, y_um, r_um], ...]) and `scene_seed` build the scene.
    let mut cfg_map = opts.clone();
    let mut particles = Vec::new();
    if let Some(v) = cfg_map.remove("particles") {
        let arr = v.into_array().or_else(|_| {
            fail("sem(): option `particles` must be an array of [x_um, y_um, r_um]")
        })?;
        for (i, p) in arr.iter().enumerate() {
            let q = p
                .clone()
                .into_array()
                .ok()
                .filter(|q| q.len() == 3)
                .ok_or_else(|| format!("sem(): particles[{i}] must be [x_um, y_um, r_um]"))?;
            let n = |k: usize| args::num(&q[k], "sem", &format!("particles[{i}]"));
            particles.push(Particle::new([n(0)?, n(1)?], n(2)?));
        }
    }
    let run_seed = session.borrow().seed;
    let scene_seed = match cfg_map.remove("scene_seed") {
        Some(v) => args::count(&v, "sem", "scene_seed", i64::MAX)? as u64,
        None => derived_seed(run_seed, "scene"),
    };
    if !cfg_map.contains_key("seed") {
        cfg_map.insert(
            "seed".into(),
            (derived_seed(run_seed, "sem") as i64 & i64::MAX).into(),
        );
    }
    let json =
        super::to_json_plain(&Dynamic::from_map(cfg_map)).map_err(|t| format!("sem(): {t}"))?;
    let cfg: SemConfig = serde_json::from_value(json).map_err(|e| {
        format!(
            "sem(): {e} (options are the SemConfig fields of docs/vision.md, plus {})",
            SEM_EXTRA.join(", ")
        )
    })?;
    let scene = SceneConfig {
        seed: scene_seed,
        particles,
        ..Default::default()
    };
    Ok(SemHandle(Rc::new(RefCell::new(
        Sem::new(cfg, scene).map_err(lib_err("sem"))?,
    ))))
}

/// A localizer on `template` with the named matching backend (`rust`, or `opencv` in builds
/// with the `opencv` feature).
fn make_localizer(template: Template, backend: &str, func: &str) -> RhaiResult<LocalizerHandle> {
    let cfg = LocalizerConfig::default();
    let l = match backend {
        "rust" => Localizer::new(template, cfg),
        #[cfg(feature = "opencv")]
        "opencv" => Localizer::with_matcher(template, Box::new(crate::vision::OpenCvMatcher), cfg),
        #[cfg(not(feature = "opencv"))]
        "opencv" => {
            return fail(format!(
                "{func}(): this nanompc was built without OpenCV; rebuild with \
                 `cargo build --release --features opencv` (needs libopencv-dev clang libclang-dev)"
            ))
        }
        other => {
            return fail(format!(
                "{func}(): option `backend` = `{other}` is unknown (expected rust or opencv)"
            ))
        }
    }
    .map_err(lib_err(func))?;
    Ok(LocalizerHandle(Rc::new(RefCell::new(l))))
}

fn localize(
    session: &SessionRef,
    l: &LocalizerHandle,
    img: &ImageHandle,
    predicted: Option<[f64; 2]>,
) -> RhaiResult<Map> {
    let m =
        l.0.borrow_mut()
            .localize_um(&img.0, predicted)
            .map_err(lib_err("localize"))?;
    let df = localization_frame(std::slice::from_ref(&m)).map_err(lib_err("localize"))?;
    let table = LOCALIZATION_TABLE.name;
    session
        .borrow_mut()
        .append_frame(table, table, df)
        .map_err(lib_err("localize"))?;
    Ok(measurement_map(&m))
}

pub struct VisionModule;

impl ScriptModule for VisionModule {
    fn name(&self) -> &'static str {
        "vision"
    }

    fn register(&self, engine: &mut Engine, session: &SessionRef) {
        engine
            .register_type_with_name::<SemHandle>("Sem")
            .register_type_with_name::<ImageHandle>("Image")
            .register_type_with_name::<LocalizerHandle>("Localizer")
            .register_type_with_name::<ReplayHandle>("Replay")
            .register_type_with_name::<RecorderHandle>("Recorder")
            .register_type_with_name::<FolderHandle>("FolderSource");
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "recorder",
            ["folder: string", "Recorder"],
            move |folder: &str| -> RhaiResult<RecorderHandle> {
                let sess = s.upgrade().expect("session");
                let p = if std::path::Path::new(folder).is_absolute() {
                    std::path::PathBuf::from(folder)
                } else {
                    sess.borrow().run().dir().join(folder)
                };
                let r = crate::vision::FrameRecorder::create(&p, BitDepth::Sixteen)
                    .map_err(lib_err("recorder"))?;
                Ok(RecorderHandle(Rc::new(RefCell::new(r))))
            }
        );
        reg!(
            engine,
            "record",
            ["recorder: Recorder", "image: Image", "string"],
            |r: &mut RecorderHandle, img: ImageHandle| -> RhaiResult<String> {
                let p = r.0.borrow_mut().record(&img.0).map_err(lib_err("record"))?;
                Ok(p.display().to_string())
            }
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "sem",
            ["options: map", "Sem"],
            move |opts: Map| -> RhaiResult<SemHandle> {
                make_sem(&s.upgrade().expect("session"), opts)
            }
        );
        reg!(
            engine,
            "capture",
            ["sem: Sem", "stage: Stage", "Image"],
            |m: &mut SemHandle, st: StageHandle| -> RhaiResult<ImageHandle> {
                let mut stage = st.stage.borrow_mut();
                let f =
                    m.0.borrow_mut()
                        .acquire(stage.as_mut())
                        .map_err(lib_err("capture"))?;
                Ok(ImageHandle(Rc::new(f)))
            }
        );
        reg!(
            engine,
            "render",
            ["sem: Sem", "stage_xy_um: array", "Image"],
            |m: &mut SemHandle, xy: Array| -> RhaiResult<ImageHandle> {
                if xy.len() != 2 {
                    return fail("render(): `stage_xy_um` must be [x_um, y_um]");
                }
                let p = [
                    args::num(&xy[0], "render", "stage_xy_um")?,
                    args::num(&xy[1], "render", "stage_xy_um")?,
                ];
                let f =
                    m.0.borrow_mut()
                        .render_static(p, 0.0)
                        .map_err(lib_err("render"))?;
                Ok(ImageHandle(Rc::new(f)))
            }
        );
        reg!(
            engine,
            "localizer",
            ["sem: Sem", "Localizer"],
            |m: &mut SemHandle| -> RhaiResult<LocalizerHandle> {
                let size = crate::feedback::TEMPLATE_SIZE_PX;
                let t =
                    m.0.borrow_mut()
                        .probe_template(size, size)
                        .map_err(lib_err("localizer"))?;
                make_localizer(t, "rust", "localizer")
            }
        );
        reg!(
            engine,
            "localizer",
            ["sem: Sem", "options: map", "Localizer"],
            |m: &mut SemHandle, opts: Map| -> RhaiResult<LocalizerHandle> {
                let o = Options::new(&opts, "localizer", &["backend"])?;
                let size = crate::feedback::TEMPLATE_SIZE_PX;
                let t =
                    m.0.borrow_mut()
                        .probe_template(size, size)
                        .map_err(lib_err("localizer"))?;
                make_localizer(t, &o.text_or("backend", "rust")?, "localizer")
            }
        );
        reg!(
            engine,
            "localizer",
            ["image: Image", "options: map", "Localizer"],
            |img: &mut ImageHandle, opts: Map| -> RhaiResult<LocalizerHandle> {
                let o = Options::new(
                    &opts,
                    "localizer",
                    &["x_px", "y_px", "width_px", "height_px", "backend"],
                )?;
                let (w, h) = (img.0.width() as f64, img.0.height() as f64);
                let x = o.num_or("x_px", f64::NAN, 0.0, w, "px")?;
                let y = o.num_or("y_px", f64::NAN, 0.0, h, "px")?;
                if x.is_nan() || y.is_nan() {
                    return fail(
                        "localizer(): options `x_px` and `y_px` (the clicked tip) are required",
                    );
                }
                let tw = o.count_or("width_px", 41, 10_000)?;
                let th = o.count_or("height_px", 41, 10_000)?;
                let t = Template::around(&img.0, [x, y], tw, th).map_err(lib_err("localizer"))?;
                make_localizer(t, &o.text_or("backend", "rust")?, "localizer")
            }
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "load_template",
            ["path: string", "anchor_px: array", "Localizer"],
            move |path: &str, anchor: Array| -> RhaiResult<LocalizerHandle> {
                let sess = s.upgrade().expect("session");
                let p = sess.borrow().resolve_path(path);
                let a = if anchor.is_empty() {
                    None
                } else if anchor.len() == 2 {
                    Some([
                        args::num(&anchor[0], "load_template", "anchor_px")?,
                        args::num(&anchor[1], "load_template", "anchor_px")?,
                    ])
                } else {
                    return fail("load_template(): `anchor_px` must be [] or [x_px, y_px]");
                };
                let t = Template::load(&p, a).map_err(lib_err("load_template"))?;
                make_localizer(t, "rust", "load_template")
            }
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "localize",
            ["localizer: Localizer", "image: Image", "map"],
            move |l: &mut LocalizerHandle, img: ImageHandle| -> RhaiResult<Map> {
                localize(&s.upgrade().expect("session"), l, &img, None)
            }
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "localize",
            [
                "localizer: Localizer",
                "image: Image",
                "predicted_um: array",
                "map"
            ],
            move |l: &mut LocalizerHandle, img: ImageHandle, p: Array| -> RhaiResult<Map> {
                if p.len() != 2 {
                    return fail("localize(): `predicted_um` must be [x_um, y_um]");
                }
                let q = [
                    args::num(&p[0], "localize", "predicted_um")?,
                    args::num(&p[1], "localize", "predicted_um")?,
                ];
                localize(&s.upgrade().expect("session"), l, &img, Some(q))
            }
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "save_png",
            ["image: Image", "path: string", "()"],
            move |img: &mut ImageHandle, path: &str| -> RhaiResult<()> {
                let sess = s.upgrade().expect("session");
                // Relative paths land in the run folder: frames are run outputs.
                let p = if std::path::Path::new(path).is_absolute() {
                    std::path::PathBuf::from(path)
                } else {
                    sess.borrow().run().dir().join(path)
                };
                if let Some(dir) = p.parent() {
                    std::fs::create_dir_all(dir).map_err(lib_err("save_png"))?;
                }
                img.0
                    .save_png(&p, BitDepth::Eight)
                    .map_err(lib_err("save_png"))
            }
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "save_template",
            ["localizer: Localizer", "path: string", "map"],
            move |l: &mut LocalizerHandle, path: &str| -> RhaiResult<Map> {
                let sess = s.upgrade().expect("session");
                // Like save_png: relative paths land in the run folder.
                let p = if std::path::Path::new(path).is_absolute() {
                    std::path::PathBuf::from(path)
                } else {
                    sess.borrow().run().dir().join(path)
                };
                let files =
                    l.0.borrow()
                        .template()
                        .save(&p)
                        .map_err(lib_err("save_template"))?;
                let mut m = Map::new();
                let s = |p: &std::path::Path| Dynamic::from(p.display().to_string());
                m.insert("image".into(), s(&files.image));
                m.insert(
                    "mask".into(),
                    files.mask.as_deref().map(s).unwrap_or(Dynamic::UNIT),
                );
                m.insert("meta".into(), s(&files.meta));
                Ok(m)
            }
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "load_template",
            ["path: string", "Localizer"],
            move |path: &str| -> RhaiResult<LocalizerHandle> {
                let sess = s.upgrade().expect("session");
                let p = sess.borrow().resolve_path(path);
                let t = Template::load_saved(&p).map_err(lib_err("load_template"))?;
                make_localizer(t, "rust", "load_template")
            }
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "load_image",
            ["path: string", "Image"],
            move |path: &str| -> RhaiResult<ImageHandle> {
                let sess = s.upgrade().expect("session");
                let p = sess.borrow().resolve_path(path);
                let f =
                    Frame::load(&p, 1.0, [0.0, 0.0], 0.0, 0.0).map_err(lib_err("load_image"))?;
                Ok(ImageHandle(Rc::new(f)))
            }
        );
        reg!(
            engine,
            "width",
            ["image: Image", "int"],
            |i: &mut ImageHandle| i.0.width() as i64
        );
        reg!(
            engine,
            "height",
            ["image: Image", "int"],
            |i: &mut ImageHandle| i.0.height() as i64
        );
        reg!(
            engine,
            "t_start_s",
            ["image: Image", "float"],
            |i: &mut ImageHandle| i.0.t_start_s()
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "replay",
            ["folder: string", "Replay"],
            move |folder: &str| -> RhaiResult<ReplayHandle> {
                let sess = s.upgrade().expect("session");
                let p = sess.borrow().resolve_path(folder);
                let r =
                    ReplayFolder::open(&p, ReplayConfig::default()).map_err(lib_err("replay"))?;
                Ok(ReplayHandle(Rc::new(RefCell::new(r))))
            }
        );
        reg!(
            engine,
            "len",
            ["replay: Replay", "int"],
            |r: &mut ReplayHandle| r.0.borrow().len() as i64
        );
        reg!(
            engine,
            "next_image",
            ["replay: Replay", "Image"],
            |r: &mut ReplayHandle| -> RhaiResult<ImageHandle> {
                let f =
                    r.0.borrow_mut()
                        .next_frame()
                        .map_err(lib_err("next_image"))?;
                Ok(ImageHandle(Rc::new(f)))
            }
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "folder_source",
            ["folder: string", "options: map", "FolderSource"],
            move |folder: &str, opts: Map| -> RhaiResult<FolderHandle> {
                let sess = s.upgrade().expect("session");
                let p = sess.borrow().resolve_path(folder);
                let json = super::to_json_plain(&Dynamic::from_map(opts))
                    .map_err(|t| format!("folder_source(): {t}"))?;
                let serde_json::Value::Object(map) = json else {
                    return fail("folder_source(): options must be a map");
                };
                let cfg = crate::vision::source::settings_from_map(map, "folder_source", &[])
                    .map_err(lib_err("folder_source"))?;
                let src =
                    crate::vision::FolderSource::open(&p, cfg).map_err(lib_err("folder_source"))?;
                Ok(FolderHandle(Rc::new(RefCell::new(src))))
            }
        );
        reg!(
            engine,
            "next_image",
            ["source: FolderSource", "Image"],
            |f: &mut FolderHandle| -> RhaiResult<ImageHandle> {
                let frame = f.0.borrow_mut().next_or_timeout();
                Ok(ImageHandle(Rc::new(frame.map_err(lib_err("next_image"))?)))
            }
        );
        reg!(
            engine,
            "wait_image",
            ["source: FolderSource", "timeout_s: number", "Image or ()"],
            |f: &mut FolderHandle, timeout: Dynamic| -> RhaiResult<Dynamic> {
                let t = args::num_in(&timeout, "wait_image", "timeout_s", 0.0, 1.0e5, "s")?;
                let frame =
                    f.0.borrow_mut()
                        .wait_frame(std::time::Duration::from_secs_f64(t))
                        .map_err(lib_err("wait_image"))?;
                Ok(frame.map_or(Dynamic::UNIT, |fr| Dynamic::from(ImageHandle(Rc::new(fr)))))
            }
        );
        reg!(
            engine,
            "detect_obstacles",
            ["image: Image", "r_s_margin_um: number", "array"],
            |img: &mut ImageHandle, margin: Dynamic| -> RhaiResult<Array> {
                let margin =
                    args::num_in(&margin, "detect_obstacles", "r_s_margin_um", 0.0, 1e4, "µm")?;
                let found = detect_obstacles(&img.0, &DetectionConfig::default())
                    .map_err(lib_err("detect_obstacles"))?;
                found
                    .iter()
                    .map(|d| {
                        let r_c = d.disc.radius_um;
                        let ob = Obstacle::new(d.disc.center_um, r_c, r_c + margin)
                            .map_err(lib_err("detect_obstacles"))?;
                        Ok(Dynamic::from(ObstacleHandle(ob)))
                    })
                    .collect()
            }
        );
        reg!(
            engine,
            "center_um",
            ["obstacle: Obstacle", "array"],
            |o: &mut ObstacleHandle| -> Array {
                let c = o.0.center_um();
                vec![c[0].into(), c[1].into()]
            }
        );
        reg!(
            engine,
            "r_c_um",
            ["obstacle: Obstacle", "float"],
            |o: &mut ObstacleHandle| o.0.r_c_um()
        );
        reg!(
            engine,
            "r_s_um",
            ["obstacle: Obstacle", "float"],
            |o: &mut ObstacleHandle| o.0.r_s_um()
        );
    }
}

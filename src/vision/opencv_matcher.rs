//! OpenCV backend of template matching (cargo feature `opencv`): `imgproc::match_template` with
//! `TM_CCOEFF_NORMED` on the search region's window of the frame, with the template's mask when
//! it has one. It produces the same score map as [`PureRustMatcher`](super::PureRustMatcher)
//! (same definition), so the localizer's peak refinement gives the same positions.

use super::matcher::{ScoreMap, SearchRegion, Template, TemplateMatcher};
use super::{Frame, VisionError};
use opencv::core::{Mat, MatTraitConst, CV_8UC1};
use opencv::{core, imgproc};

/// Template matching through OpenCV.
#[derive(Debug, Clone, Copy, Default)]
pub struct OpenCvMatcher;

fn cv_err(e: opencv::Error) -> VisionError {
    VisionError::Backend(format!("opencv: {e}"))
}

impl TemplateMatcher for OpenCvMatcher {
    fn name(&self) -> &'static str {
        "opencv"
    }

    fn match_region(
        &self,
        frame: &Frame,
        template: &Template,
        region: SearchRegion,
        out: &mut ScoreMap,
    ) -> Result<(), VisionError> {
        template.check_fits(frame)?;
        let (tw, th) = (template.width(), template.height());
        // The frame window whose valid positions are exactly the region.
        let ww = region.width() + tw - 1;
        let wh = region.height() + th - 1;
        let mut window = Vec::with_capacity(ww * wh);
        for y in region.y0..region.y0 + wh {
            window.extend_from_slice(&frame.row(y)[region.x0..region.x0 + ww]);
        }
        let img = Mat::new_rows_cols_with_data(wh as i32, ww as i32, &window).map_err(cv_err)?;
        let tpl = Mat::new_rows_cols_with_data(th as i32, tw as i32, template.pixels())
            .map_err(cv_err)?;
        let mut result = Mat::default();
        match template.mask() {
            Some(mask) => {
                let m: Vec<u8> = mask.iter().map(|&b| if b { 255 } else { 0 }).collect();
                let mask =
                    Mat::new_rows_cols_with_data(th as i32, tw as i32, &m).map_err(cv_err)?;
                debug_assert_eq!(mask.typ(), CV_8UC1);
                imgproc::match_template(&img, &tpl, &mut result, imgproc::TM_CCOEFF_NORMED, &mask)
                    .map_err(cv_err)?;
            }
            None => imgproc::match_template(
                &img,
                &tpl,
                &mut result,
                imgproc::TM_CCOEFF_NORMED,
                &core::no_array(),
            )
            .map_err(cv_err)?,
        }
        out.reset(region);
        for j in 0..region.height() {
            for i in 0..region.width() {
                let v = *result.at_2d::<f32>(j as i32, i as i32).map_err(cv_err)?;
                // OpenCV leaves NaN/inf where the window is flat; the pure-Rust backend scores 0.
                out.scores[j * region.width() + i] = if v.is_finite() { v } else { 0.0 };
            }
        }
        Ok(())
    }
}

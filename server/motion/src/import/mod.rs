//! Importers, one module per format. Each takes text or bytes plus a source name (used in
//! every error message and, without directories and extension, as the clip name) and never
//! panics on malformed input.

pub mod bvh;
pub mod cmu;
pub mod deepmimic;
pub mod g1;
pub mod npy;
pub mod smpl;

/// Metres per inch.
pub(crate) const INCH_M: f64 = 0.0254;

/// The clip name of a source name: without directories and extension (`amc/02/02_01.amc` →
/// `02_01`).
pub(crate) fn clip_name(source_name: &str) -> String {
    let file = source_name.rsplit(['/', '\\']).next().unwrap_or(source_name);
    match file.rfind('.') {
        Some(dot) if dot > 0 => file[..dot].to_owned(),
        _ => file.to_owned(),
    }
}

/// A token for an error message, cut to a readable length.
pub(crate) fn show(token: &str) -> String {
    const MAX_CHARS: usize = 40;
    if token.chars().count() <= MAX_CHARS {
        token.to_owned()
    } else {
        let cut: String = token.chars().take(MAX_CHARS).collect();
        format!("{cut}…")
    }
}

/// A finite number.
pub(crate) fn number(token: &str) -> Result<f64, String> {
    let v: f64 = token.parse().map_err(|_| format!("`{}` is not a number", show(token)))?;
    if v.is_finite() { Ok(v) } else { Err(format!("value `{}` is not finite", show(token))) }
}

/// Parses `n` finite numbers; the message names `what` on a count mismatch.
pub(crate) fn numbers<'a>(
    tokens: impl Iterator<Item = &'a str>,
    expected: usize,
    what: &str,
) -> Result<Vec<f64>, String> {
    let values = tokens.map(number).collect::<Result<Vec<f64>, String>>()?;
    if values.len() != expected {
        return Err(format!("expected {expected} values for {what}, got {}", values.len()));
    }
    Ok(values)
}

/// A frame rate given by a caller.
pub(crate) fn check_fps(source_name: &str, fps: f64) -> Result<(), crate::MotionError> {
    if fps.is_finite() && fps > 0.0 {
        Ok(())
    } else {
        Err(crate::MotionError::invalid(source_name, format!("frame rate {fps} is not positive")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clip_names_and_numbers() {
        assert_eq!(clip_name("amc/02/02_01.amc"), "02_01");
        assert_eq!(clip_name("C:\\x\\walk.bvh"), "walk");
        assert_eq!(clip_name(".hidden"), ".hidden");
        assert_eq!(clip_name("plain"), "plain");
        assert!(number("nan").is_err());
        assert!(number("-inf").is_err());
        assert!(number("1.5e-3").is_ok());
        let long = "x".repeat(100);
        assert!(number(&long).expect_err("refused").contains('…'));
    }
}

//! Video-backed camera features (`dtype: "video"`, mp4 in any codec the system ffmpeg decodes: AV1, H.264, ...),
//! decoded with the `ffmpeg` CLI a whole episode of one camera at a time.
//!
//! One call per episode and camera: `-ss max(0, from_timestamp - 0.5/fps)` before `-i` (accurate seek: frames
//! before that time are dropped, and the half-frame margin keeps float rounding of the episode's start time
//! from skipping its first frame), then `-frames:v <length>`. Frames come back as binary PPM (`P6`) rather than
//! headerless rawvideo: the same rgb24 pixels, but each frame states its size, so a video whose size differs from
//! `meta/info.json` is refused instead of being cut into wrong frames.

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use anyhow::{anyhow, bail, ensure, Result};

/// How ffmpeg is named in errors when it cannot be run.
pub const INSTALL_HINT: &str = "install it (`apt-get install ffmpeg`)";
/// The last this many bytes of ffmpeg's stderr go into an error.
const STDERR_TAIL: usize = 2000;

/// Looks `ffmpeg` up on PATH.
pub fn find_ffmpeg() -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path).map(|d| d.join("ffmpeg")).find(|p| p.is_file())
}

/// One episode of one video camera, as RGB8 frames.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DecodedClip {
    pub height: u32,
    pub width: u32,
    /// `frames` frames of `height * width * 3` bytes, row-major RGB, back to back.
    pub rgb8: Vec<u8>,
}

impl DecodedClip {
    fn frame_bytes(&self) -> usize {
        self.height as usize * self.width as usize * 3
    }

    pub fn frames(&self) -> usize {
        self.rgb8.len() / self.frame_bytes()
    }

    /// Frame `index` (row-major H x W x 3); panics out of range.
    pub fn frame(&self, index: usize) -> &[u8] {
        let n = self.frame_bytes();
        &self.rgb8[index * n..(index + 1) * n]
    }
}

/// What to decode: `frames` frames of `feature` from `file`, starting at `from_timestamp` seconds.
#[derive(Debug, Clone, Copy)]
pub(super) struct ClipRequest<'a> {
    pub ffmpeg: &'a Path,
    pub file: &'a Path,
    pub feature: &'a str,
    pub from_timestamp: f64,
    pub fps: f64,
    pub frames: usize,
    pub height: u32,
    pub width: u32,
}

pub(super) fn decode_clip(req: &ClipRequest<'_>) -> Result<DecodedClip> {
    let file = req.file;
    ensure!(file.is_file(), "video file {} (feature {:?}) is missing", file.display(), req.feature);
    let seek = (req.from_timestamp - 0.5 / req.fps).max(0.0);
    let mut cmd = Command::new(req.ffmpeg);
    cmd.args(["-nostdin", "-v", "error", "-ss", &format!("{seek:.6}"), "-i"])
        .arg(file)
        .args(["-map", "0:v:0", "-frames:v", &req.frames.to_string()])
        .args(["-f", "image2pipe", "-c:v", "ppm", "-pix_fmt", "rgb24", "pipe:1"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let mut child = cmd.spawn().map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => {
            anyhow!("cannot run ffmpeg ({}): not found; {INSTALL_HINT}", req.ffmpeg.display())
        }
        _ => anyhow!("cannot run ffmpeg ({}): {e}", req.ffmpeg.display()),
    })?;
    let mut stderr = child.stderr.take().expect("stderr is piped");
    // Drained on its own thread so a chatty ffmpeg cannot block on a full stderr pipe while we read stdout.
    let stderr_reader = std::thread::spawn(move || {
        let mut text = Vec::new();
        let _ = stderr.read_to_end(&mut text);
        text
    });
    let mut stdout = BufReader::new(child.stdout.take().expect("stdout is piped"));
    let read = read_ppm_frames(&mut stdout, req.frames, req.width, req.height);
    if read.is_err() {
        // A wrong frame size stops reading early: stop ffmpeg too rather than wait for it to fill the pipe.
        let _ = child.kill();
    }
    drop(stdout);
    let status = child.wait().map_err(|e| anyhow!("waiting for ffmpeg: {e}"))?;
    let stderr = String::from_utf8_lossy(&stderr_reader.join().unwrap_or_default()).into_owned();
    let what = || {
        format!(
            "decoding {} (feature {:?}) from {seek:.6} s with {}",
            file.display(),
            req.feature,
            req.ffmpeg.display()
        )
    };
    let rgb8 = match read {
        Err(e) => bail!("{}: {e:#}", what()),
        Ok(_) if !status.success() => bail!("{}: ffmpeg failed ({status}): {}", what(), tail(&stderr)),
        Ok(rgb8) => rgb8,
    };
    let clip = DecodedClip { height: req.height, width: req.width, rgb8 };
    ensure!(
        clip.frames() == req.frames,
        "{}: ffmpeg decoded only {} frames, but the episode has {} (a video shorter than the episode, or a wrong \
         from_timestamp?)",
        what(),
        clip.frames(),
        req.frames
    );
    Ok(clip)
}

fn tail(stderr: &str) -> String {
    let text = stderr.trim();
    if text.is_empty() {
        return "(no error output)".into();
    }
    let start = text.len().saturating_sub(STDERR_TAIL);
    let start = (start..text.len()).find(|&i| text.is_char_boundary(i)).unwrap_or(0);
    format!("{}{}", if start > 0 { "..." } else { "" }, &text[start..])
}

/// Reads up to `max` binary PPM frames of `width` x `height` (maxval 255) into one buffer, stopping early at the
/// end of the stream.
fn read_ppm_frames(r: &mut impl BufRead, max: usize, width: u32, height: u32) -> Result<Vec<u8>> {
    let frame_bytes = width as usize * height as usize * 3;
    let mut rgb8 = Vec::with_capacity(max * frame_bytes);
    for frame in 0..max {
        let mut magic = [0u8; 2];
        match r.read(&mut magic[..1])? {
            0 => break,
            _ => r.read_exact(&mut magic[1..])?,
        }
        ensure!(&magic == b"P6", "frame {frame}: ffmpeg's output is not a binary PPM frame");
        let (w, h, maxval) = (header_number(r)?, header_number(r)?, header_number(r)?);
        ensure!(
            (w, h) == (width, height),
            "frame {frame} is {w}x{h} (width x height), but meta/info.json says {width}x{height}"
        );
        ensure!(maxval == 255, "frame {frame} has maxval {maxval}, expected 8-bit (255)");
        let start = rgb8.len();
        rgb8.resize(start + frame_bytes, 0);
        r.read_exact(&mut rgb8[start..]).map_err(|e| anyhow!("frame {frame} is truncated: {e}"))?;
    }
    Ok(rgb8)
}

/// One decimal number of a PPM header, with the whitespace before it and the one byte after it.
fn header_number(r: &mut impl BufRead) -> Result<u32> {
    let mut value: Option<u32> = None;
    loop {
        let mut byte = [0u8; 1];
        r.read_exact(&mut byte).map_err(|e| anyhow!("truncated PPM header: {e}"))?;
        match (byte[0], value) {
            (b'0'..=b'9', v) => {
                let digit = u32::from(byte[0] - b'0');
                value = Some(
                    v.unwrap_or(0)
                        .checked_mul(10)
                        .and_then(|v| v.checked_add(digit))
                        .ok_or_else(|| anyhow!("PPM header number overflows"))?,
                );
            }
            (b, None) if b.is_ascii_whitespace() => {}
            (b, Some(v)) if b.is_ascii_whitespace() => return Ok(v),
            (b, _) => bail!("unexpected byte {b:#04x} in a PPM header"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ppm(width: u32, height: u32, fill: u8) -> Vec<u8> {
        let mut out = format!("P6\n{width} {height}\n255\n").into_bytes();
        out.extend(std::iter::repeat_n(fill, (width * height * 3) as usize));
        out
    }

    #[test]
    fn ppm_frames_are_read_back_to_back() {
        let stream = [ppm(2, 1, 7), ppm(2, 1, 9)].concat();
        let rgb8 = read_ppm_frames(&mut stream.as_slice(), 5, 2, 1).unwrap();
        assert_eq!(rgb8, [7, 7, 7, 7, 7, 7, 9, 9, 9, 9, 9, 9]);
        assert_eq!(read_ppm_frames(&mut stream.as_slice(), 1, 2, 1).unwrap().len(), 6, "stops at max");
    }

    #[test]
    fn wrong_or_broken_ppm_frames_are_refused() {
        let err = read_ppm_frames(&mut ppm(1, 2, 0).as_slice(), 1, 2, 1).unwrap_err().to_string();
        assert!(err.contains("1x2") && err.contains("says 2x1"), "{err}");
        let truncated = ppm(2, 1, 0);
        let err = read_ppm_frames(&mut &truncated[..truncated.len() - 1], 1, 2, 1).unwrap_err().to_string();
        assert!(err.contains("truncated"), "{err}");
        let err = read_ppm_frames(&mut &b"GIF89a"[..], 1, 2, 1).unwrap_err().to_string();
        assert!(err.contains("not a binary PPM"), "{err}");
    }

    #[test]
    fn stderr_tails_are_short() {
        assert_eq!(tail("  \n"), "(no error output)");
        let long = "x".repeat(3 * STDERR_TAIL);
        assert!(tail(&long).starts_with("...") && tail(&long).len() == STDERR_TAIL + 3);
    }
}

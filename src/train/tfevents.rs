//! TensorBoard event files: scalars as TensorFlow `Event` protos in TFRecord framing, the format TensorBoard
//! (and every tool that reads its logs) opens. Written here because the one crate for it, tensorboard-rs,
//! is tied to protobuf 2 and image 0.23; the format is small: each record is
//! `u64 length, masked crc32c(length), data, masked crc32c(data)`, little-endian.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// `tensorflow.Event`, the fields a scalar log uses.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Event {
    #[prost(double, tag = "1")]
    pub wall_time: f64,
    #[prost(int64, tag = "2")]
    pub step: i64,
    #[prost(oneof = "What", tags = "3, 5")]
    pub what: Option<What>,
}

#[derive(Clone, PartialEq, prost::Oneof)]
pub enum What {
    /// The first event of a file: "brain.Event:2".
    #[prost(string, tag = "3")]
    FileVersion(String),
    #[prost(message, tag = "5")]
    Summary(Summary),
}

/// `tensorflow.Summary`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Summary {
    #[prost(message, repeated, tag = "1")]
    pub value: Vec<SummaryValue>,
}

/// `tensorflow.Summary.Value` with a `simple_value` (a member of its `value` oneof; the same bytes on the wire).
#[derive(Clone, PartialEq, prost::Message)]
pub struct SummaryValue {
    #[prost(string, tag = "1")]
    pub tag: String,
    #[prost(float, optional, tag = "2")]
    pub simple_value: Option<f32>,
}

/// TFRecord's checksum: crc32c, rotated and offset so that a checksum of data holding checksums stays strong.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    let crc = crc32c::crc32c(data);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// One TFRecord: the framed bytes of `data`.
pub fn record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc32c(data).to_le_bytes());
    out
}

/// Appends scalars to a new event file `events.out.tfevents.<unix seconds>.<host>.<pid>.<n>` in a directory.
pub struct EventWriter {
    file: BufWriter<File>,
    path: PathBuf,
}

fn now_unix() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

impl EventWriter {
    /// Creates the event file in `dir` (created if needed), starting with the file-version event.
    pub fn create(dir: &Path) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_else(|_| "localhost".into());
        let now = now_unix();
        // TensorFlow's naming: time, host, pid and a per-process counter, so two writers never collide.
        static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let name = format!("events.out.tfevents.{}.{}.{}.{n}", now as u64, host.trim(), std::process::id());
        let path = dir.join(name);
        let mut writer = Self { file: BufWriter::new(File::create_new(&path)?), path };
        writer.write(&Event { wall_time: now, step: 0, what: Some(What::FileVersion("brain.Event:2".into())) })?;
        Ok(writer)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes the scalars of one step and flushes them (TensorBoard reads the file while it grows).
    pub fn scalars(&mut self, step: u64, scalars: &[(&str, f64)]) -> std::io::Result<()> {
        let value = scalars
            .iter()
            .map(|(tag, v)| SummaryValue { tag: tag.to_string(), simple_value: Some(*v as f32) })
            .collect();
        self.write(&Event { wall_time: now_unix(), step: step as i64, what: Some(What::Summary(Summary { value })) })
    }

    fn write(&mut self, event: &Event) -> std::io::Result<()> {
        self.file.write_all(&record(&prost::Message::encode_to_vec(event)))?;
        self.file.flush()
    }
}

/// The events of a file written by [`EventWriter`], each record's length and checksums verified.
pub fn read_events(path: &Path) -> anyhow::Result<Vec<Event>> {
    let bytes = std::fs::read(path)?;
    let mut rest = bytes.as_slice();
    let mut events = Vec::new();
    while !rest.is_empty() {
        anyhow::ensure!(rest.len() >= 12, "a truncated record header");
        let (len_bytes, after) = rest.split_at(8);
        let len = u64::from_le_bytes(len_bytes.try_into()?) as usize;
        anyhow::ensure!(u32::from_le_bytes(after[..4].try_into()?) == masked_crc32c(len_bytes), "length checksum");
        let after = &after[4..];
        anyhow::ensure!(after.len() >= len + 4, "a truncated record");
        let (data, after) = after.split_at(len);
        anyhow::ensure!(u32::from_le_bytes(after[..4].try_into()?) == masked_crc32c(data), "data checksum");
        events.push(<Event as prost::Message>::decode(data)?);
        rest = &after[4..];
    }
    Ok(events)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_and_its_mask_match_the_published_values() {
        // CRC-32C check value (RFC 3720 / iSCSI): "123456789" -> 0xE3069283.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xE306_9283);
        // TensorFlow's mask, ((crc >> 15) | (crc << 17)) + 0xa282ead8 mod 2^32, worked out by hand.
        assert_eq!(masked_crc32c(b"123456789"), 0xC78A_B0E5);
    }

    #[test]
    fn written_scalars_read_back_with_their_steps_and_checksums() {
        let dir = tempfile::tempdir().unwrap();
        let mut writer = EventWriter::create(dir.path()).unwrap();
        writer.scalars(10, &[("loss/td", 0.5), ("lr", 1e-4)]).unwrap();
        writer.scalars(20, &[("loss/td", 0.25)]).unwrap();
        let events = read_events(writer.path()).unwrap();
        assert_eq!(events.len(), 3);
        assert_eq!(events[0].what, Some(What::FileVersion("brain.Event:2".into())));
        let Some(What::Summary(s)) = &events[1].what else { panic!("{:?}", events[1]) };
        assert_eq!((events[1].step, s.value[0].tag.as_str(), s.value[0].simple_value), (10, "loss/td", Some(0.5)));
        assert_eq!(s.value[1].simple_value, Some(1e-4));
        // A flipped byte is caught by the checksum.
        let mut bytes = std::fs::read(writer.path()).unwrap();
        let last = bytes.len() - 6;
        bytes[last] ^= 1;
        std::fs::write(writer.path(), bytes).unwrap();
        assert!(read_events(writer.path()).is_err());
    }
}

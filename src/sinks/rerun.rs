//! Rerun recording of every stage, on the log's timelines (`log_time`, `stamp`, `frame`).
//!
//! Entity layout (a scene graph in the left camera's optical frame):
//! ```text
//! world                      view coordinates RDF (x right, y down, z forward)
//! world/camera               pinhole of the left rectified camera (logged when it changes)
//! world/camera/image         left camera image (logs matched from camera images)
//! world/camera/depth/input   measured depth (m), obstacles removed = holes; in the 3-D view
//!                            the viewer back-projects it through the pinhole: the measured
//!                            points, coloured by depth
//! world/camera/depth/filled  depth after inpainting
//! world/camera/mask          obstacle mask (segmentation)
//! world/camera/normals       surface normals of the filled disparity (RGB)
//! world/points/measured      measured points in the camera's colours (frames matched from
//!                            camera images; they replace the back-projected depth in 3-D)
//! world/camera/provenance    where each output pixel came from: measured (grey), other
//!                            frames (cyan), generated (magenta)
//! world/points/fused         points filled from other frames (cyan)
//! world/points/generated     inpainted points (magenta)
//! world/mesh                 triangulated surface, generated vertices magenta
//! ```
//!
//! The recording opens in the layout of [`send_layout`], its 3-D eye behind and above the
//! camera.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use rerun::external::re_log_encoding::{Encoder, EncodingOptions};
use rerun::RecordingStream;

use super::{Processed, Sink};
use crate::disparity::Disparity;
use crate::error::{Error, Result};
use crate::StereoCamera;

/// Where the recording goes.
#[derive(Clone, Debug)]
pub enum RerunTarget {
    File(std::path::PathBuf),
    Spawn,
    Connect(String),
}

pub struct RerunSink {
    rec: RecordingStream,
    /// The recording file, when the target is one: finished explicitly, so that its errors
    /// reach the run.
    file: Option<Arc<RrdWriter>>,
    /// Frames and estimated bytes logged since the last flush.
    pending_frames: u64,
    pending_bytes: usize,
    /// Whether the layout has the camera image's view (sent with the first matched frame).
    image_layout: bool,
    /// The last pinhole logged, as (fx, fy, cx, cy, width, height).
    pinhole: Option<[f32; 6]>,
    /// Depths beyond this (m) are left out of the pictures, as they are of the points and meshes;
    /// both depth pictures share the colour range [0, max_depth] so they compare pixel by pixel.
    max_depth: f32,
}

/// Blocking flushes: the recording stream queues data for its sink without bound, so
/// flushing now and then applies back-pressure and keeps memory flat. A flush comes after at
/// least `FLUSH_EVERY` frames once they hold `FLUSH_BYTES`, and after `FLUSH_MAX_FRAMES`
/// frames in any case. Each flush ends a chunk per entity, and the file keeps a footer entry
/// per chunk until it closes, so small frames are gathered into fewer, larger chunks.
const FLUSH_EVERY: u64 = 4;
const FLUSH_BYTES: usize = 2 << 20;
const FLUSH_MAX_FRAMES: u64 = 256;

/// Longest wait for the recording's writer: a writer that makes no progress for this long
/// (a stalled disk or viewer) fails the run instead of hanging it.
const FLUSH_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(60);

/// The file sink keeps a footer entry for every chunk until the recording closes, so memory
/// grows with the number of chunks. The default batcher cuts a chunk every 200 ms, which is
/// about one per entity per frame. Here an entity's frames accumulate until the blocking flush
/// every `FLUSH_EVERY` frames (or 4 MiB, whichever comes first), and become one chunk. That
/// bounds what the batcher holds and makes the chunk layout independent of timing.
fn batcher() -> rerun::log::ChunkBatcherConfig {
    rerun::log::ChunkBatcherConfig {
        flush_tick: std::time::Duration::MAX,
        flush_num_bytes: 4 * 1024 * 1024,
        ..rerun::log::ChunkBatcherConfig::DEFAULT
    }
}

/// The viewer's layout: the 3-D scene beside one 2-D view per picture. The viewer's own
/// heuristic stacks every image under the pinhole into one view, where the top layer hides
/// the rest, and its default 3-D eye looks down on the scene from far away.
///
/// The SDK's `Blueprint` builder cannot set a view's eye, so the blueprint archetypes are
/// logged here directly, to a blueprint stream of their own, under fixed view ids.
fn send_layout(rec: &RecordingStream, camera_image: bool) -> Result<()> {
    use rerun::blueprint::components::{
        ColumnShare, ContainerKind, IncludedContent, QueryExpression, RootContainer, ViewClass,
    };
    use rerun::external::re_log_types::BlueprintActivationCommand;
    use rerun::external::re_sdk_types::blueprint::archetypes::{
        ContainerBlueprint, EyeControls3D, ViewBlueprint, ViewContents, ViewportBlueprint,
    };

    let (bp, storage) = rerun::RecordingStreamBuilder::new("depthfill")
        .blueprint()
        .memory()
        .map_err(rerr)?;
    // The viewer finds blueprint data on this timeline.
    bp.set_time_sequence("blueprint", 0);
    let id = |n: u128| uuid::Uuid::from_u128(LAYOUT_ID_BASE + n);
    let view = |n: u128, class: &str, name: &str, origin: &str, contents: Vec<String>| {
        let path = format!("view/{}", id(n));
        bp.log(
            format!("{path}/ViewContents"),
            &ViewContents::new(contents.into_iter().map(|q| QueryExpression(q.into()))),
        )?;
        bp.log(
            path.as_str(),
            &ViewBlueprint::new(ViewClass(class.into()))
                .with_display_name(name)
                .with_space_origin(origin),
        )?;
        Ok::<_, rerun::RecordingStreamError>(IncludedContent(path.into()))
    };
    let container = |n: u128, kind: ContainerKind, contents: Vec<IncludedContent>| {
        let path = format!("container/{}", id(n));
        let mut arch = ContainerBlueprint::new(kind).with_contents(contents);
        if kind == ContainerKind::Horizontal {
            arch = arch.with_col_shares([ColumnShare(3.0.into()), ColumnShare(2.0.into())]);
        }
        bp.log(path.as_str(), &arch)?;
        Ok::<_, rerun::RecordingStreamError>(IncludedContent(path.into()))
    };
    let picture = |n: u128, name: &str, contents: &[&str]| {
        let contents = contents.iter().map(|c| format!("+ /world/camera/{c}"));
        view(n, "2D", name, "/world/camera", contents.collect())
    };
    (|| {
        // In 3-D, the measured points are the input depth seen through the pinhole (4 bytes a
        // pixel, against 12 and more for points); matched frames log coloured points instead.
        let measured = if camera_image {
            "+ /world/points/measured"
        } else {
            "+ /world/camera/depth/input"
        };
        let scene = view(
            1,
            "3D",
            "scene: measured and generated points, mesh",
            "/world",
            [
                "+ $origin/**",
                "- /world/camera/**",
                "+ /world/camera",
                measured,
            ]
            .map(String::from)
            .to_vec(),
        )?;
        // In the camera's optical frame (x right, y down, z forward): behind and above the
        // camera, looking down the road.
        bp.log(
            format!("view/{}/EyeControls3D", id(1)),
            &EyeControls3D::new()
                .with_position([0.0, -4.0, -8.0])
                .with_look_target([0.0, 1.0, 15.0])
                .with_eye_up([0.0, -1.0, 0.0]),
        )?;
        let mut pictures = Vec::new();
        if camera_image {
            pictures.push(picture(7, "left camera image", &["image"])?);
        }
        pictures.extend([
            picture(2, "input depth and obstacle mask", &["depth/input", "mask"])?,
            picture(3, "filled depth", &["depth/filled"])?,
            picture(
                8,
                "provenance: measured grey, other frames cyan, generated magenta",
                &["provenance"],
            )?,
            picture(4, "surface normals of the filled disparity", &["normals"])?,
        ]);
        let column = container(5, ContainerKind::Vertical, pictures)?;
        container(6, ContainerKind::Horizontal, vec![scene, column])?;
        bp.log(
            "viewport",
            &ViewportBlueprint::new().with_root_container(RootContainer(id(6).into())),
        )
    })()
    .map_err(rerr)?;
    bp.flush_blocking().map_err(rerr)?;
    let msgs = storage.take();
    let blueprint_id = match msgs.first() {
        Some(m) => m.store_id().clone(),
        None => return Err(Error::Rerun("empty blueprint".into())),
    };
    rec.send_blueprint(
        msgs,
        BlueprintActivationCommand {
            blueprint_id,
            make_active: true,
            make_default: true,
        },
    );
    Ok(())
}

/// Ids of the layout's containers and views (any fixed UUIDs would do).
const LAYOUT_ID_BASE: u128 = 0xd3f7_0000_0000_4000_8000_0000_0000_0000;

const NORMALS_VIEW_GAIN: f32 = 8.0;
/// Generated (inpainted) points: one fixed colour, apart from the depth colour map.
const GENERATED_COLOR: [u8; 3] = [255, 0, 200];
const FUSED_COLOR: [u8; 3] = [0, 200, 255];
const MEASURED_GREY: [u8; 3] = [150, 150, 150];

fn rerr(e: impl std::fmt::Display) -> Error {
    Error::Rerun(e.to_string())
}

/// About the bytes one frame adds to the recording: two depth pictures, the mask, the
/// normals, the points (12 bytes, plus a 2-byte class id when measured) and the mesh.
fn logged_bytes(p: &Processed) -> usize {
    let px = p.filled.filled.data.len();
    let mesh = p
        .mesh
        .as_ref()
        .map_or(0, |m| m.vertices.len() * 16 + m.triangles.len() * 12);
    // Measured points are logged (with colours) for matched frames only, with the image.
    let matched = p
        .filled
        .frame
        .images
        .as_ref()
        .map_or(0, |_| px * 3 + p.cloud.len() * 16);
    px * (4 + 4 + 1 + 3 + 3) + p.cloud.filled_count() * 12 + mesh + matched
}

impl RerunSink {
    fn flush(&mut self) -> Result<()> {
        self.pending_frames = 0;
        self.pending_bytes = 0;
        let r = self.rec.flush_with_timeout(FLUSH_TIMEOUT);
        // The file's own error names the file and its cause.
        if let (Err(rerun::sink::SinkFlushError::Failed { message }), Some(f)) = (&r, &self.file) {
            return Err(f.fail(message.clone()));
        }
        r.map_err(rerr)
    }

    pub fn new(target: &RerunTarget, max_depth: f32) -> Result<Self> {
        let b = rerun::RecordingStreamBuilder::new("depthfill");
        let mut file = None;
        let rec = match target {
            RerunTarget::File(p) => {
                let writer = RrdWriter::create(p)?;
                file = Some(writer.clone());
                let sinks: Vec<Box<dyn rerun::sink::LogSink>> = vec![Box::new(RrdFile(writer))];
                b.batcher_config(batcher()).set_sinks(sinks).map_err(rerr)?
            }
            // A live viewer wants frames as they come: the default batcher.
            RerunTarget::Spawn => b.spawn().map_err(rerr)?,
            RerunTarget::Connect(url) => b.connect_grpc_opts(url.clone()).map_err(rerr)?,
        };
        send_layout(&rec, false)?;
        rec.log_static("world", &rerun::ViewCoordinates::RDF())
            .map_err(rerr)?;
        rec.log_static(
            "world/camera/mask",
            &rerun::AnnotationContext::new([
                (
                    0,
                    "background",
                    rerun::Rgba32::from_unmultiplied_rgba(0, 0, 0, 0),
                ),
                (1, "obstacle", rerun::Rgba32::from_rgb(230, 40, 40)),
            ]),
        )
        .map_err(rerr)?;
        Ok(RerunSink {
            rec,
            file,
            pending_frames: 0,
            pending_bytes: 0,
            image_layout: false,
            pinhole: None,
            max_depth,
        })
    }

    fn depth_image(&self, d: &Disparity, cam: &StereoCamera) -> rerun::DepthImage {
        let mut bytes = vec![0u8; d.data.len() * 4];
        for (b, &v) in bytes.chunks_exact_mut(4).zip(&d.data) {
            let z = cam.depth(v).filter(|&z| z <= self.max_depth);
            b.copy_from_slice(&z.unwrap_or(0.0).to_le_bytes());
        }
        rerun::DepthImage::from_data_type_and_bytes(
            bytes,
            [d.width as u32, d.height as u32],
            rerun::ChannelDatatype::F32,
        )
        .with_meter(1.0)
        .with_colormap(rerun::components::Colormap::Turbo)
        .with_depth_range([0.0, self.max_depth as f64])
    }
}

/// The recording file, encoded on a writer thread of its own (so encoding overlaps the
/// batcher's work). The SDK's own file sink ends its writer thread at the first I/O error,
/// after which every flush waits for it forever; this writer keeps draining after an error
/// and answers every flush with it, so a full disk stops the run with its cause.
struct RrdFile(Arc<RrdWriter>);

struct RrdWriter {
    path: PathBuf,
    tx: Mutex<Option<crossbeam_channel::Sender<Command>>>,
    thread: Mutex<Option<std::thread::JoinHandle<()>>>,
}

enum Command {
    Log(rerun::log::LogMsg),
    Flush(crossbeam_channel::Sender<std::result::Result<(), String>>),
    /// Writes the footer, closes the file and ends the thread.
    Finish(crossbeam_channel::Sender<std::result::Result<(), String>>),
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn write_loop(mut encoder: Encoder<File>, rx: crossbeam_channel::Receiver<Command>) {
    let mut error: Option<String> = None;
    for cmd in rx {
        match cmd {
            Command::Log(msg) => {
                if error.is_none() {
                    if let Err(e) = encoder.append(&msg) {
                        error = Some(e.to_string());
                    }
                }
            }
            Command::Flush(reply) => {
                if error.is_none() {
                    if let Err(e) = encoder.flush_blocking() {
                        error = Some(e.to_string());
                    }
                }
                let _ = reply.send(error.clone().map_or(Ok(()), Err));
            }
            Command::Finish(reply) => {
                if error.is_none() {
                    if let Err(e) = encoder.finish().and_then(|_| encoder.flush_blocking()) {
                        error = Some(e.to_string());
                    }
                }
                // Finished (or failed): dropping it writes nothing more.
                let _ = encoder.into_inner();
                let _ = reply.send(error.map_or(Ok(()), Err));
                return;
            }
        }
    }
}

impl RrdWriter {
    fn create(path: &Path) -> Result<Arc<Self>> {
        let file = File::create(path).map_err(|e| Error::io(path, e))?;
        let encoder = Encoder::new_eager(
            rerun::external::re_build_info::CrateVersion::LOCAL,
            EncodingOptions::PROTOBUF_COMPRESSED,
            file,
        )
        .map_err(|e| Error::io(path, std::io::Error::other(e.to_string())))?;
        let (tx, rx) = crossbeam_channel::bounded(1024);
        let thread = std::thread::Builder::new()
            .name("rrd-writer".into())
            .spawn(move || write_loop(encoder, rx))
            .map_err(|e| Error::io(path, e))?;
        Ok(Arc::new(RrdWriter {
            path: path.to_path_buf(),
            tx: Mutex::new(Some(tx)),
            thread: Mutex::new(Some(thread)),
        }))
    }

    fn fail(&self, msg: String) -> Error {
        Error::io(&self.path, std::io::Error::other(msg))
    }

    /// Sends `make(reply)` and waits for the answer.
    fn ask(
        &self,
        make: impl FnOnce(crossbeam_channel::Sender<std::result::Result<(), String>>) -> Command,
        timeout: std::time::Duration,
    ) -> std::result::Result<(), String> {
        let (reply, answer) = crossbeam_channel::bounded(1);
        let sent = lock(&self.tx)
            .as_ref()
            .is_some_and(|tx| tx.send(make(reply)).is_ok());
        if !sent {
            return Err("the recording is already closed".into());
        }
        match answer.recv_timeout(timeout) {
            Ok(r) => r,
            Err(_) => Err(format!(
                "the recording's writer made no progress in {timeout:?}"
            )),
        }
    }

    /// Writes the footer and closes the file; later messages are dropped.
    fn finish(&self) -> Result<()> {
        let r = self.ask(Command::Finish, FLUSH_TIMEOUT);
        lock(&self.tx).take();
        if r.is_ok() {
            if let Some(t) = lock(&self.thread).take() {
                let _ = t.join();
            }
        }
        r.map_err(|e| self.fail(e))
    }
}

impl rerun::sink::LogSink for RrdFile {
    fn send(&self, msg: rerun::log::LogMsg) {
        if let Some(tx) = lock(&self.0.tx).as_ref() {
            let _ = tx.send(Command::Log(msg));
        }
    }

    fn flush_blocking(
        &self,
        timeout: std::time::Duration,
    ) -> std::result::Result<(), rerun::sink::SinkFlushError> {
        self.0
            .ask(Command::Flush, timeout)
            .map_err(rerun::sink::SinkFlushError::failed)
    }

    fn defers_finalization_to_shutdown(&self) -> bool {
        true
    }
}

impl Sink for RerunSink {
    fn write(&mut self, p: &Processed) -> Result<()> {
        let f = &p.filled.frame;
        let rec = &self.rec;
        rec.set_time(
            "log_time",
            rerun::TimeCell::from_timestamp_nanos_since_epoch(f.log_time as i64),
        );
        rec.set_time(
            "stamp",
            rerun::TimeCell::from_timestamp_nanos_since_epoch(f.stamp as i64),
        );
        rec.set_time_sequence("frame", f.index as i64);
        let (w, h) = (f.disparity.width, f.disparity.height);
        let cam = &f.camera;
        let pinhole = [cam.fx, cam.fy, cam.cx, cam.cy, w as f64, h as f64].map(|v| v as f32);
        if self.pinhole != Some(pinhole) {
            rec.log(
                "world/camera",
                &rerun::Pinhole::from_focal_length_and_resolution(
                    [pinhole[0], pinhole[1]],
                    [pinhole[4], pinhole[5]],
                )
                .with_principal_point([pinhole[2], pinhole[3]])
                .with_image_plane_distance(2.0),
            )
            .map_err(rerr)?;
            self.pinhole = Some(pinhole);
        }
        if let Some(im) = &f.images {
            if !self.image_layout {
                send_layout(rec, true)?;
                self.image_layout = true;
            }
            let size = [im.left.width as u32, im.left.height as u32];
            let img = match &im.colour {
                Some(c) => rerun::Image::from_rgb24(c.concat(), size),
                None => rerun::Image::from_l8(crate::stereo::grey::to_u8(&im.left), size),
            };
            rec.log("world/camera/image", &img).map_err(rerr)?;
        }
        // The input as the inpainter saw it: obstacle pixels removed.
        let input = match &f.mask {
            Some(m) => f.disparity.without(m),
            None => f.disparity.clone(),
        };
        if let Some(m) = &f.mask {
            let seg: Vec<u8> = m.data.iter().map(|&v| (v != 0) as u8).collect();
            rec.log(
                "world/camera/mask",
                &rerun::SegmentationImage::new(
                    seg,
                    rerun::datatypes::ImageFormat::segmentation(
                        [w as u32, h as u32],
                        rerun::ChannelDatatype::U8,
                    ),
                )
                .with_opacity(0.8),
            )
            .map_err(rerr)?;
        }
        rec.log("world/camera/depth/input", &self.depth_image(&input, cam))
            .map_err(rerr)?;
        rec.log(
            "world/camera/depth/filled",
            &self.depth_image(&p.filled.filled, cam),
        )
        .map_err(rerr)?;
        let d = &p.filled.filled;
        // Disparity slopes are a fraction of a pixel per pixel; scale them so the picture shows
        // surface orientation rather than a flat colour.
        let scaled: Vec<f32> = d.data.iter().map(|v| v * NORMALS_VIEW_GAIN).collect();
        let n = crate::surface::normals(&scaled, w, h);
        let rgb = crate::surface::normals_rgb(&n, |i| d.data[i] > 0.0);
        rec.log(
            "world/camera/normals",
            &rerun::Image::from_rgb24(rgb, [w as u32, h as u32]),
        )
        .map_err(rerr)?;

        let prov: Vec<u8> = p
            .provenance
            .iter()
            .flat_map(|&s| match s {
                crate::frame::source::MEASURED => MEASURED_GREY,
                crate::frame::source::FUSED => FUSED_COLOR,
                crate::frame::source::GENERATED => GENERATED_COLOR,
                _ => [0, 0, 0],
            })
            .collect();
        rec.log(
            "world/camera/provenance",
            &rerun::Image::from_rgb24(prov, [w as u32, h as u32]),
        )
        .map_err(rerr)?;

        let c = &p.cloud;
        let of = |code: u8| {
            c.points
                .iter()
                .zip(&c.source)
                .filter(move |(_, s)| **s == code)
                .map(|(pt, _)| *pt)
        };
        let generated = of(crate::frame::source::GENERATED);
        rec.log(
            "world/points/fused",
            &rerun::Points3D::new(of(crate::frame::source::FUSED))
                .with_colors([FUSED_COLOR])
                .with_radii([-2.0f32]),
        )
        .map_err(rerr)?;
        // Matched frames: the measured points in the camera's colours.
        if let Some(cs) = &p.colours {
            let measured = c
                .points
                .iter()
                .zip(cs)
                .zip(&c.filled)
                .filter(|(_, f)| **f == 0);
            let (pts, cols): (Vec<[f32; 3]>, Vec<rerun::Color>) = measured
                .map(|((pt, c), _)| (*pt, rerun::Color::from_rgb(c[0], c[1], c[2])))
                .unzip();
            rec.log(
                "world/points/measured",
                &rerun::Points3D::new(pts)
                    .with_colors(cols)
                    .with_radii([-2.0f32]),
            )
            .map_err(rerr)?;
        }
        rec.log(
            "world/points/generated",
            &rerun::Points3D::new(generated)
                .with_colors([GENERATED_COLOR])
                .with_radii([-2.0f32]),
        )
        .map_err(rerr)?;
        if let Some(m) = &p.mesh {
            let colors = m.filled.iter().map(|&fl| {
                if fl != 0 {
                    GENERATED_COLOR
                } else {
                    [180, 180, 180]
                }
            });
            rec.log(
                "world/mesh",
                &rerun::Mesh3D::new(m.vertices.iter().copied())
                    .with_triangle_indices(
                        m.triangles
                            .iter()
                            .map(|t| rerun::datatypes::UVec3D::from(*t)),
                    )
                    .with_vertex_colors(colors.map(|c| rerun::Rgba32::from_rgb(c[0], c[1], c[2]))),
            )
            .map_err(rerr)?;
        }
        self.pending_frames += 1;
        self.pending_bytes += logged_bytes(p);
        if self.pending_frames >= FLUSH_MAX_FRAMES
            || (self.pending_frames >= FLUSH_EVERY && self.pending_bytes >= FLUSH_BYTES)
        {
            self.flush()?;
        }
        Ok(())
    }

    fn finish(&mut self) -> Result<()> {
        self.flush()?;
        match &self.file {
            Some(f) => f.finish(),
            None => Ok(()),
        }
    }
}

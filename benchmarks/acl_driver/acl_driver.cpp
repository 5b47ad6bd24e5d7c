// acl_driver: compress one clip with ACL (nfrechette/acl, MIT, header-only) and write back its decompressed poses.
//
// Our own small driver against ACL's public API, for benchmarks/bench_acl_reference.py; no ACL code lives in this
// repository: the headers are found through ACL_ROOT and RTM_ROOT at build time (see build.sh beside this file).
//
// Usage: acl_driver IN OUT [--precision P] [--shell D] [--level L] [--full] [--no-preprocess] [--repeat N]
//   IN  (little-endian): "DFACLIN1", uint32 bones, uint32 samples, float32 sample_rate, int32 parents[bones]
//       (-1 for a root), float32 samples x bones x 10 (rotation x y z w, translation x y z, scale x y z, local).
//   OUT: "DFACLOUT", uint32 bones, uint32 samples, float32 samples x bones x 10, ACL's decompressed local poses
//       at sample i (time min(i / rate, duration), nearest sample, as ACL's own error measure seeks).
//   --precision P, --shell D: every track's precision and shell distance, in the clip's units.
//   --full: lossless formats (quatf_full, vector3f_full) and no pre-processing: the conversion check.
//   --level L: ACL's compression level (lowest, low, medium, high, highest, automatic; the default's is automatic).
//   --no-preprocess: skip pre_process_track_list (ACL's tools run it, with the recommended actions, lossy).
// stdout: one JSON line: compressed bytes (compressed_tracks::get_size()), compress seconds (median of N),
// decompress microseconds per pose (median over N passes over every sample), ACL's own measured max error.

#include "acl/core/ansi_allocator.h"
#include "acl/core/floating_point_exceptions.h"
#include "acl/compression/compress.h"
#include "acl/compression/pre_process.h"
#include "acl/compression/track_error.h"
#include "acl/decompression/decompress.h"

#include <algorithm>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <string>
#include <vector>

using namespace acl;

namespace
{
	struct pose_writer final : public track_writer
	{
		explicit pose_writer(float* out_) : out(out_) {}

		void RTM_SIMD_CALL write_rotation(uint32_t track_index, rtm::quatf_arg0 rotation)
		{
			float* p = out + track_index * 10;
			p[0] = rtm::quat_get_x(rotation);
			p[1] = rtm::quat_get_y(rotation);
			p[2] = rtm::quat_get_z(rotation);
			p[3] = rtm::quat_get_w(rotation);
		}

		void RTM_SIMD_CALL write_translation(uint32_t track_index, rtm::vector4f_arg0 translation)
		{
			float* p = out + track_index * 10 + 4;
			p[0] = rtm::vector_get_x(translation);
			p[1] = rtm::vector_get_y(translation);
			p[2] = rtm::vector_get_z(translation);
		}

		void RTM_SIMD_CALL write_scale(uint32_t track_index, rtm::vector4f_arg0 scale)
		{
			float* p = out + track_index * 10 + 7;
			p[0] = rtm::vector_get_x(scale);
			p[1] = rtm::vector_get_y(scale);
			p[2] = rtm::vector_get_z(scale);
		}

		float* out;
	};

	[[noreturn]] void fail(const std::string& message)
	{
		std::fprintf(stderr, "acl_driver: %s\n", message.c_str());
		std::exit(2);
	}

	template<typename T>
	T read_value(std::ifstream& in, const char* what)
	{
		T value;
		if (!in.read(reinterpret_cast<char*>(&value), sizeof(T)))
			fail(std::string("input truncated reading ") + what + " at offset " + std::to_string(in.tellg()));
		return value;
	}

	double seconds_since(std::chrono::steady_clock::time_point start)
	{
		return std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
	}

	double median(std::vector<double> values)
	{
		std::sort(values.begin(), values.end());
		return values[values.size() / 2];
	}

	// Every sample of every track, decompressed into `out` (samples x bones x 10).
	template<typename context_type>
	void decompress_all(context_type& context, uint32_t bones, uint32_t samples, float rate, float duration,
						float* out)
	{
		for (uint32_t i = 0; i < samples; ++i)
		{
			pose_writer writer(out + size_t(i) * bones * 10);
			context.seek(std::min(float(i) / rate, duration), sample_rounding_policy::nearest);
			context.decompress_tracks(writer);
		}
	}

	// Decompress every sample `repeat` times (microseconds per pose into `us`, the poses into `out`); ACL's own
	// max error of the compressed tracks against the raw ones.
	template<typename settings_type>
	float decompress_and_measure(iallocator& allocator, const track_array_qvvf& tracks,
								 const compressed_tracks& compressed, const itransform_error_metric& error_metric,
								 int repeat, uint32_t bones, uint32_t samples, float rate, float duration,
								 std::vector<float>& out, std::vector<double>& us)
	{
		decompression_context<settings_type> context;
		if (!context.initialize(compressed))
			fail("decompression_context::initialize failed");
		for (int r = 0; r < repeat; ++r)
		{
			const auto start = std::chrono::steady_clock::now();
			decompress_all(context, bones, samples, rate, duration, out.data());
			us.push_back(seconds_since(start) * 1e6 / samples);
		}
		return calculate_compression_error(allocator, tracks, context, error_metric).error;
	}
}

int main(int argc, char** argv)
{
	if (argc < 3)
		fail("usage: acl_driver IN OUT [--precision P] [--shell D] [--level L] [--full] [--no-preprocess] "
			 "[--repeat N]");
	float precision = 0.01F;
	float shell = 3.0F;
	bool full = false;
	bool preprocess = true;
	int repeat = 3;
	compression_level8 level = compression_level8::automatic;
	bool level_set = false;
	for (int i = 3; i < argc; ++i)
	{
		const std::string arg = argv[i];
		if (arg == "--precision" && i + 1 < argc)
			precision = std::strtof(argv[++i], nullptr);
		else if (arg == "--shell" && i + 1 < argc)
			shell = std::strtof(argv[++i], nullptr);
		else if (arg == "--repeat" && i + 1 < argc)
			repeat = std::max(1, std::atoi(argv[++i]));
		else if (arg == "--level" && i + 1 < argc)
		{
			if (!get_compression_level(argv[++i], level))
				fail(std::string("unknown compression level ") + argv[i]);
			level_set = true;
		}
		else if (arg == "--full")
			full = true;
		else if (arg == "--no-preprocess")
			preprocess = false;
		else
			fail("unknown argument " + arg);
	}

	std::ifstream in(argv[1], std::ios::binary);
	if (!in)
		fail(std::string("cannot open ") + argv[1]);
	char magic[8];
	if (!in.read(magic, 8) || std::memcmp(magic, "DFACLIN1", 8) != 0)
		fail("input does not start with DFACLIN1");
	const uint32_t bones = read_value<uint32_t>(in, "bones");
	const uint32_t samples = read_value<uint32_t>(in, "samples");
	const float rate = read_value<float>(in, "sample rate");
	if (bones == 0 || bones > 65535 || samples == 0 || samples > 10000000 || !(rate > 0.0F))
		fail("bad header: " + std::to_string(bones) + " bones, " + std::to_string(samples) + " samples");
	std::vector<int32_t> parents(bones);
	for (uint32_t b = 0; b < bones; ++b)
	{
		parents[b] = read_value<int32_t>(in, "parents");
		if (parents[b] >= int32_t(b) || parents[b] < -1)
			fail("bone " + std::to_string(b) + ": parent " + std::to_string(parents[b]) + " is not an earlier bone");
	}
	std::vector<float> raw(size_t(samples) * bones * 10);
	if (!in.read(reinterpret_cast<char*>(raw.data()), std::streamsize(raw.size() * sizeof(float))))
		fail("input truncated in the samples");

	ansi_allocator allocator;
	track_array_qvvf tracks(allocator, bones);
	for (uint32_t b = 0; b < bones; ++b)
	{
		track_desc_transformf desc;
		desc.output_index = b;
		desc.parent_index = parents[b] < 0 ? k_invalid_track_index : uint32_t(parents[b]);
		desc.precision = precision;
		desc.shell_distance = shell;
		track_qvvf track = track_qvvf::make_reserve(desc, allocator, samples, rate);
		for (uint32_t i = 0; i < samples; ++i)
		{
			const float* p = raw.data() + (size_t(i) * bones + b) * 10;
			track[i] = rtm::qvv_set(rtm::quat_set(p[0], p[1], p[2], p[3]), rtm::vector_set(p[4], p[5], p[6]),
									rtm::vector_set(p[7], p[8], p[9]));
		}
		tracks[b] = std::move(track);
	}

	qvvf_transform_error_metric error_metric;
	compression_settings settings = get_default_compression_settings();
	if (full)
	{
		settings.rotation_format = rotation_format8::quatf_full;
		settings.translation_format = vector_format8::vector3f_full;
		settings.scale_format = vector_format8::vector3f_full;
		settings.optimize_loops = false;
		settings.keyframe_stripping.strip_trivial = false;
	}
	settings.error_metric = &error_metric;
	if (level_set)
		settings.level = level;

	if (preprocess && !full)
	{
		pre_process_settings_t pre;
		pre.actions = pre_process_actions::recommended;
		pre.precision_policy = pre_process_precision_policy::lossy;
		pre.error_metric = &error_metric;
		const error_result result = pre_process_track_list(allocator, pre, tracks);
		if (result.any())
			fail(std::string("pre_process_track_list: ") + result.c_str());
	}

	scope_disable_fp_exceptions fp_off;
	compressed_tracks* compressed = nullptr;
	std::vector<double> compress_seconds;
	for (int r = 0; r < repeat; ++r)
	{
		if (compressed != nullptr)
			allocator.deallocate(compressed, compressed->get_size());
		compressed = nullptr;
		output_stats stats;
		const auto start = std::chrono::steady_clock::now();
		const error_result result = compress_track_list(allocator, tracks, settings, compressed, stats);
		compress_seconds.push_back(seconds_since(start));
		if (result.any())
			fail(std::string("compress_track_list: ") + result.c_str());
	}

	const float duration = compressed->get_duration();
	std::vector<float> out(raw.size());
	std::vector<double> decompress_us;
	float acl_max_error = 0.0F;
	if (full)  // the debug settings decompress every format, the lossless ones included
		acl_max_error = decompress_and_measure<debug_transform_decompression_settings>(
			allocator, tracks, *compressed, error_metric, repeat, bones, samples, rate, duration, out, decompress_us);
	else
		acl_max_error = decompress_and_measure<default_transform_decompression_settings>(
			allocator, tracks, *compressed, error_metric, repeat, bones, samples, rate, duration, out, decompress_us);

	std::ofstream file(argv[2], std::ios::binary);
	file.write("DFACLOUT", 8);
	file.write(reinterpret_cast<const char*>(&bones), sizeof(bones));
	file.write(reinterpret_cast<const char*>(&samples), sizeof(samples));
	file.write(reinterpret_cast<const char*>(out.data()), std::streamsize(out.size() * sizeof(float)));
	if (!file)
		fail(std::string("cannot write ") + argv[2]);

	std::printf("{\"compressed_bytes\": %u, \"compress_seconds\": %.6f, \"decompress_us_per_pose\": %.4f, "
				"\"acl_max_error\": %.9g, \"samples\": %u, \"duration\": %.9g}\n",
				compressed->get_size(), median(compress_seconds), median(decompress_us), acl_max_error,
				compressed->get_num_samples_per_track(), duration);
	allocator.deallocate(compressed, compressed->get_size());
	return 0;
}

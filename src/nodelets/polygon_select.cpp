#include "softtrack/polygon_select.h"

#include <cmath>
#include <cstring>
#include <sstream>
#include <stdexcept>

#include <opencv2/imgproc.hpp>

namespace softtrack
{
namespace
{
/// Byte offset of the float32 field `name`, or -1.
int floatFieldOffset(const sensor_msgs::PointCloud2& cloud, const std::string& name)
{
  for (const auto& f : cloud.fields)
    if (f.name == name && f.datatype == sensor_msgs::PointField::FLOAT32 && f.count >= 1)
      return static_cast<int>(f.offset);
  return -1;
}

struct XYZ
{
  int x, y, z;
};

XYZ xyzOffsets(const sensor_msgs::PointCloud2& cloud)
{
  const std::string problem = checkOrganizedCloud(cloud);
  if (!problem.empty())
    throw std::invalid_argument(problem);
  return XYZ{ floatFieldOffset(cloud, "x"), floatFieldOffset(cloud, "y"), floatFieldOffset(cloud, "z") };
}

inline bool finitePoint(const uint8_t* p, const XYZ& o)
{
  float x, y, z;
  std::memcpy(&x, p + o.x, 4);
  std::memcpy(&y, p + o.y, 4);
  std::memcpy(&z, p + o.z, 4);
  return std::isfinite(x) && std::isfinite(y) && std::isfinite(z);
}
}  // namespace

std::string checkOrganizedCloud(const sensor_msgs::PointCloud2& cloud)
{
  std::ostringstream why;
  for (const char* name : { "x", "y", "z" })
  {
    const int offset = floatFieldOffset(cloud, name);
    if (offset < 0)
      return std::string("cloud has no float32 field ") + name;
    if (static_cast<std::size_t>(offset) + 4 > cloud.point_step)
    {
      why << "cloud field " << name << " at offset " << offset << " lies outside its " << cloud.point_step
          << "-byte points";
      return why.str();
    }
  }
  if (cloud.is_bigendian)
    return "cloud is big-endian";
  if (cloud.height <= 1 || cloud.width == 0)
  {
    why << "cloud is not organized (" << cloud.width << "x" << cloud.height << ")";
    return why.str();
  }
  // size_t arithmetic: the uint32 products overflow 32 bits for absurd sizes.
  const std::size_t row_bytes = static_cast<std::size_t>(cloud.width) * cloud.point_step;
  const std::size_t needed = static_cast<std::size_t>(cloud.row_step) * cloud.height;
  if (cloud.row_step < row_bytes || cloud.data.size() < needed)
  {
    why << "cloud data (" << cloud.data.size() << " bytes, row_step " << cloud.row_step
        << ") does not hold its " << cloud.width << "x" << cloud.height << " points of " << cloud.point_step
        << " bytes";
    return why.str();
  }
  return "";
}

std::string checkConstraintSize(uint32_t image_width, uint32_t image_height, uint32_t cloud_width,
                                uint32_t cloud_height)
{
  std::ostringstream why;
  if (image_width == 0 || image_height == 0 || cloud_width == 0 || cloud_height == 0)
  {
    why << "constraint image " << image_width << "x" << image_height << ", cloud " << cloud_width << "x"
        << cloud_height << ": a size is zero";
    return why.str();
  }
  const double sx = static_cast<double>(cloud_width) / image_width;
  const double sy = static_cast<double>(cloud_height) / image_height;
  if (std::fabs(sx - sy) > 0.02 * std::max(sx, sy))
  {
    why << "constraint image " << image_width << "x" << image_height << " does not match the "
        << cloud_width << "x" << cloud_height << " cloud (scales " << sx << " and " << sy << ")";
    return why.str();
  }
  return "";
}

std::string checkConstraintPolygon(const std::vector<cv::Point2f>& polygon, uint32_t image_width,
                                   uint32_t image_height)
{
  std::ostringstream why;
  if (polygon.size() < 3)
  {
    why << "polygon has " << polygon.size() << " vertices (at least 3)";
    return why.str();
  }
  const float max_x = 10.0f * image_width, max_y = 10.0f * image_height;
  for (std::size_t i = 0; i < polygon.size(); ++i)
  {
    const cv::Point2f& p = polygon[i];
    if (!std::isfinite(p.x) || !std::isfinite(p.y))
    {
      why << "polygon vertex " << i << " is not finite (" << p.x << ", " << p.y << ")";
      return why.str();
    }
    if (std::fabs(p.x) > max_x || std::fabs(p.y) > max_y)
    {
      why << "polygon vertex " << i << " (" << p.x << ", " << p.y << ") is far outside the " << image_width
          << "x" << image_height << " image";
      return why.str();
    }
  }
  return "";
}

std::vector<cv::Point2f> scalePolygon(const std::vector<cv::Point2f>& polygon, int image_width,
                                      int image_height, int cloud_width, int cloud_height)
{
  std::vector<cv::Point2f> out(polygon);
  if (image_width <= 0 || image_height <= 0)
    return out;
  const float sx = static_cast<float>(cloud_width) / image_width;
  const float sy = static_cast<float>(cloud_height) / image_height;
  // pixel centres map to pixel centres
  for (auto& p : out)
    p = cv::Point2f((p.x + 0.5f) * sx - 0.5f, (p.y + 0.5f) * sy - 0.5f);
  return out;
}

sensor_msgs::PointCloud2 selectInsidePolygon(const sensor_msgs::PointCloud2& cloud,
                                             const std::vector<cv::Point2f>& polygon)
{
  const XYZ o = xyzOffsets(cloud);
  sensor_msgs::PointCloud2 out;
  out.header = cloud.header;
  out.fields = cloud.fields;
  out.is_bigendian = cloud.is_bigendian;
  out.point_step = cloud.point_step;
  out.height = 1;
  out.is_dense = true;
  out.width = 0;
  out.row_step = 0;
  if (polygon.size() < 3)
    return out;

  // Rasterise the polygon once at 1/16 px precision; then walk only its bounding rows.
  const int w = static_cast<int>(cloud.width), h = static_cast<int>(cloud.height);
  std::vector<cv::Point> pts;
  pts.reserve(polygon.size());
  for (const auto& p : polygon)
    pts.emplace_back(cvRound(p.x * 16.f), cvRound(p.y * 16.f));
  cv::Rect box = cv::boundingRect(pts);
  const int y0 = std::max(0, box.y / 16 - 1), y1 = std::min(h, (box.y + box.height) / 16 + 2);
  const int x0 = std::max(0, box.x / 16 - 1), x1 = std::min(w, (box.x + box.width) / 16 + 2);
  if (y0 >= y1 || x0 >= x1)
    return out;
  cv::Mat mask = cv::Mat::zeros(y1 - y0, x1 - x0, CV_8U);
  for (auto& p : pts)
    p -= cv::Point(x0 * 16, y0 * 16);
  const cv::Point* ptr = pts.data();
  const int n = static_cast<int>(pts.size());
  cv::fillPoly(mask, &ptr, &n, 1, cv::Scalar(255), cv::LINE_8, 4);

  out.data.resize(static_cast<size_t>(cv::countNonZero(mask)) * cloud.point_step);
  uint8_t* dst = out.data.data();
  size_t count = 0;
  for (int y = y0; y < y1; ++y)
  {
    const uint8_t* mrow = mask.ptr<uint8_t>(y - y0);
    const uint8_t* row = cloud.data.data() + static_cast<size_t>(y) * cloud.row_step;
    for (int x = x0; x < x1; ++x)
    {
      if (!mrow[x - x0])
        continue;
      const uint8_t* p = row + static_cast<size_t>(x) * cloud.point_step;
      if (!finitePoint(p, o))
        continue;
      std::memcpy(dst + count * cloud.point_step, p, cloud.point_step);
      ++count;
    }
  }
  out.data.resize(count * cloud.point_step);
  out.width = static_cast<uint32_t>(count);
  out.row_step = out.width * out.point_step;
  return out;
}

std::vector<geometry_msgs::Point> polygonOnSurface(const sensor_msgs::PointCloud2& cloud,
                                                   const std::vector<cv::Point2f>& polygon,
                                                   int search_radius)
{
  const XYZ o = xyzOffsets(cloud);
  std::vector<geometry_msgs::Point> out;
  const int w = static_cast<int>(cloud.width), h = static_cast<int>(cloud.height);
  for (const auto& v : polygon)
  {
    const int cx = cvRound(v.x), cy = cvRound(v.y);
    int best = -1;
    long best_d2 = 0;
    for (int dy = -search_radius; dy <= search_radius; ++dy)
      for (int dx = -search_radius; dx <= search_radius; ++dx)
      {
        const int x = cx + dx, y = cy + dy;
        if (x < 0 || y < 0 || x >= w || y >= h)
          continue;
        const long d2 = static_cast<long>(dx) * dx + static_cast<long>(dy) * dy;
        if (best >= 0 && d2 >= best_d2)
          continue;
        const uint8_t* p = cloud.data.data() + static_cast<size_t>(y) * cloud.row_step +
                           static_cast<size_t>(x) * cloud.point_step;
        if (finitePoint(p, o))
        {
          best = y * w + x;
          best_d2 = d2;
        }
      }
    if (best < 0)
      continue;
    const uint8_t* p = cloud.data.data() + static_cast<size_t>(best / w) * cloud.row_step +
                       static_cast<size_t>(best % w) * cloud.point_step;
    float xyz[3];
    std::memcpy(&xyz[0], p + o.x, 4);
    std::memcpy(&xyz[1], p + o.y, 4);
    std::memcpy(&xyz[2], p + o.z, 4);
    geometry_msgs::Point q;
    q.x = xyz[0];
    q.y = xyz[1];
    q.z = xyz[2];
    out.push_back(q);
  }
  return out;
}

}  // namespace softtrack
